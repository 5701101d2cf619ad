"""Methane plumes, path-integrated beams, the beams file, 3D reconstruction and the emission rate."""
