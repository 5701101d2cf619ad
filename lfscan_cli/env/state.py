"""The scan state every policy (learned or baseline) and the flight loop can read.

This is the contract between the environment, the policies and the flight code: the batched env
exposes its live arrays through a ScanState (no copies), the flight loop builds one with N = 1 from
the world and the vehicles' actual positions. All index arrays are voxel indices (n, e, u).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ScanState:
    """Batched state of N leader-follower pairs; leading axis N everywhere."""

    occupied: np.ndarray
    """(N, X, Y, Z) bool: the world of each pair (may be views of shared worlds)."""
    measured: np.ndarray
    """(N, X, Y, Z) bool: voxels measured so far this episode."""
    leader_vox: np.ndarray
    """(N, 3) int64: leader voxel (n, e, u)."""
    follower_vox: np.ndarray
    """(N, 3) int64: follower voxel (n, e, u)."""
    bearing_idx: np.ndarray
    """(N,) int64 in 0..7: follower bearing from the leader (0 = north, clockwise steps of 45 deg)."""
    home_vox: np.ndarray
    """(N, 3) int64: the leader's launch voxel."""
    battery_frac: np.ndarray
    """(N, 2) float32 in [0, 1]: leader and follower movement budgets."""
    step_idx: np.ndarray
    """(N,) int64: steps taken in the current episode."""
    spacing_vox: int
    """Formation spacing in voxels (same for all N)."""

    @property
    def num(self) -> int:
        return int(self.leader_vox.shape[0])
