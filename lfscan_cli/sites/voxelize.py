"""Points -> voxels: the fast kernel the import uses, and a slow obvious one that tests compare it to."""

from __future__ import annotations

import numpy as np

_BINCOUNT_MAX = 1 << 23
"""Largest grid counted with a dense bincount (64 MB of int64); larger grids sort instead."""


def voxel_counts(ijk: np.ndarray, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Points per voxel: (flat voxel indices, counts), ascending by index, for (P, 3) int indices.

    Indices must lie inside `shape`. Small grids use one dense bincount (O(P + voxels)); large
    ones sort the P flat indices (O(P log P), memory O(P)).
    """
    x, y, z = shape
    ijk = np.asarray(ijk, dtype=np.int64)
    flat = (ijk[:, 0] * y + ijk[:, 1]) * z + ijk[:, 2]
    size = x * y * z
    if size <= _BINCOUNT_MAX and size <= 8 * max(len(flat), 1):
        counts = np.bincount(flat, minlength=size)
        idx = np.flatnonzero(counts)
        return idx, counts[idx]
    idx, counts = np.unique(flat, return_counts=True)
    return idx, counts


def voxel_counts_reference(ijk: np.ndarray, shape: tuple[int, int, int]) -> dict[tuple[int, int, int], int]:
    """The same as `voxel_counts`, one point at a time into a dict (slow, obviously right)."""
    out: dict[tuple[int, int, int], int] = {}
    for i, j, k in np.asarray(ijk).tolist():
        out[(i, j, k)] = out.get((i, j, k), 0) + 1
    return out


def voxelize_points(xyz: np.ndarray, voxel_m: float, min_points: int = 1) -> np.ndarray:
    """(V, 3) int64 indices of voxels (edge voxel_m, grid from the points' min corner) with >= min_points.

    The benchmark's unit of work: what Open3D's VoxelGrid.create_from_point_cloud computes.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    lo = xyz.min(axis=0)
    ijk = np.floor((xyz - lo) / voxel_m).astype(np.int64)
    shape = tuple(int(v) for v in ijk.max(axis=0) + 1)
    idx, counts = voxel_counts(ijk, shape)  # type: ignore[arg-type]
    idx = idx[counts >= min_points]
    return np.stack(np.unravel_index(idx, shape), axis=1).astype(np.int64)
