"""Points -> voxels: the fast kernel the import uses, and a slow obvious one that tests compare it to."""

from __future__ import annotations

import numpy as np

_BINCOUNT_MAX = 1 << 24
"""Largest grid counted with a dense bincount (128 MB of int64); larger grids sort the points instead."""
_SCATTER_MAX = 1 << 27
"""Largest grid marked with a dense bool scatter when any one point makes a voxel (128 MB)."""


def flat_counts(
    flat: np.ndarray, size: int, min_points: int = 1, *, need_counts: bool = False
) -> tuple[np.ndarray, np.ndarray | None]:
    """Voxels holding >= min_points of the points with flat indices `flat` (all in 0..size-1).

    Returns (ascending flat indices, their counts) - counts None when they were not needed
    (min_points 1) and the dense bool scatter was used. Dense arrays when the grid is small enough (O(P + size)), else one sort
    of the P indices (O(P log P), memory O(P)).
    """
    if min_points <= 1 and not need_counts and size <= _SCATTER_MAX:
        mark = np.zeros(size, dtype=np.bool_)
        mark[flat] = True
        return np.flatnonzero(mark), None
    if size <= _BINCOUNT_MAX:
        counts = np.bincount(flat, minlength=size)
        idx = np.flatnonzero(counts >= max(min_points, 1))
        return idx, counts[idx]
    s = np.sort(flat)
    starts = np.flatnonzero(np.concatenate(([True], s[1:] != s[:-1])))
    counts = np.diff(np.append(starts, len(s)))
    keep = counts >= min_points
    return s[starts[keep]], counts[keep]


def voxel_counts(ijk: np.ndarray, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Points per voxel: (flat voxel indices, counts), ascending by index, for (P, 3) int indices."""
    x, y, z = shape
    ijk = np.asarray(ijk, dtype=np.int64)
    flat = (ijk[:, 0] * y + ijk[:, 1]) * z + ijk[:, 2]
    idx, counts = flat_counts(flat, x * y * z, need_counts=True)
    assert counts is not None
    return idx, counts


def voxel_counts_reference(ijk: np.ndarray, shape: tuple[int, int, int]) -> dict[tuple[int, int, int], int]:
    """The same as `voxel_counts`, one point at a time into a dict (slow, obviously right)."""
    out: dict[tuple[int, int, int], int] = {}
    for i, j, k in np.asarray(ijk).tolist():
        out[(i, j, k)] = out.get((i, j, k), 0) + 1
    return out


def voxelize_points(
    xyz: np.ndarray, voxel_m: float, min_points: int = 1, origin: np.ndarray | None = None
) -> np.ndarray:
    """(V, 3) int64 indices of voxels (edge voxel_m) holding >= min_points of the (P, 3) points.

    The grid starts at `origin` (default: the points' min corner; no point may lie below it).
    The benchmark's unit of work: what Open3D's VoxelGrid.create_from_point_cloud computes.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    cols = [xyz[:, k] for k in range(3)]  # per-column reductions are ~10x faster than axis=0 on (P, 3)
    mins = [float(c.min()) for c in cols]
    lo = mins if origin is None else [float(v) for v in origin]
    if any(m < o for m, o in zip(mins, lo, strict=True)):
        raise ValueError("points below the grid origin")
    inv = 1.0 / voxel_m
    # Non-negative offsets: truncation is floor.
    ijk = [((c - o) * inv).astype(np.int64) for c, o in zip(cols, lo, strict=True)]
    shape = tuple(int(a.max()) + 1 for a in ijk)
    flat = ijk[0] * (shape[1] * shape[2])
    flat += ijk[1] * shape[2]
    flat += ijk[2]
    idx, _ = flat_counts(flat, shape[0] * shape[1] * shape[2], min_points)
    return np.stack(np.unravel_index(idx, shape), axis=1).astype(np.int64)
