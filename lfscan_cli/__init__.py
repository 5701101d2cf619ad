"""lfscan: mission toolkit for a leader-follower UAV pair that scans a 3D volume."""

__version__ = "0.1.0"
