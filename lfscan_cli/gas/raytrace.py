"""Exact segment-voxel intersection (Siddon 1985): which voxels a beam crosses and for how many metres.

Points are local metres (north_m, east_m, up_m) from the world origin (the min corner of voxel
(0, 0, 0)); voxel (n, e, u) spans [n, n+1) * voxel_m along north and so on. A segment's parameter
t in [0, 1] is cut at every voxel plane it crosses; each piece lies in one voxel (found from its
midpoint) and its length is (t_{k+1} - t_k) * |b - a|. Pieces outside the grid keep index -1.

`segment_voxels` is the vectorised kernel; `segment_voxels_slow` walks one segment plane by plane
and is the obvious reference the tests compare it with.
"""

from __future__ import annotations

import numpy as np


def segment_voxels(
    a_m: np.ndarray, b_m: np.ndarray, shape: tuple[int, int, int], voxel_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Voxels and lengths of M segments a -> b.

    a_m, b_m: (M, 3) local metres (north, east, up). Returns `flat` (M, K) int64 flat voxel indices
    into an array of `shape` (C order; -1 where a piece lies outside the grid or is padding) and
    `length_m` (M, K) float64 (0 for padding). Each row's lengths sum to |b - a|.
    """
    a = np.asarray(a_m, dtype=np.float64).reshape(-1, 3) / voxel_m
    b = np.asarray(b_m, dtype=np.float64).reshape(-1, 3) / voxel_m
    m = a.shape[0]
    d = b - a
    seg_len_m = np.linalg.norm(d, axis=1) * voxel_m
    cuts = [np.zeros((m, 1)), np.ones((m, 1))]
    for ax in range(3):
        lo = np.floor(np.minimum(a[:, ax], b[:, ax]))
        hi = np.floor(np.maximum(a[:, ax], b[:, ax]))
        nmax = int((hi - lo).max()) if m else 0
        if nmax == 0:
            continue
        planes = lo[:, None] + np.arange(1, nmax + 1)[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (planes - a[:, ax : ax + 1]) / d[:, ax : ax + 1]
        t = np.where(np.isfinite(t) & (t > 0) & (t < 1), t, 1.0)
        cuts.append(t)
    t = np.sort(np.concatenate(cuts, axis=1), axis=1)
    dt = np.diff(t, axis=1)
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    p = a[:, None, :] + mid[:, :, None] * d[:, None, :]
    idx = np.floor(p).astype(np.int64)
    shp = np.asarray(shape, dtype=np.int64)
    inside = np.all((idx >= 0) & (idx < shp), axis=-1)
    flat = np.ravel_multi_index(tuple(np.clip(idx, 0, shp - 1).transpose(2, 0, 1)), shape)
    length = dt * seg_len_m[:, None]
    flat = np.where(inside & (length > 0), flat, -1)
    # A zero-length piece is padding; an outside piece keeps its length so the caller can see it.
    return flat, length


def segment_voxels_slow(a_m, b_m, shape, voxel_m) -> list[tuple[tuple[int, int, int] | None, float]]:
    """One segment's pieces as [(voxel or None if outside, length_m)], by walking the planes in order."""
    a = np.asarray(a_m, dtype=np.float64) / voxel_m
    b = np.asarray(b_m, dtype=np.float64) / voxel_m
    d = b - a
    ts = {0.0, 1.0}
    for ax in range(3):
        if d[ax] == 0:
            continue
        k0, k1 = sorted((a[ax], b[ax]))
        k = np.floor(k0) + 1
        while k < k1:
            ts.add(float((k - a[ax]) / d[ax]))
            k += 1
    ts_sorted = sorted(ts)
    total = float(np.linalg.norm(d)) * voxel_m
    out: list[tuple[tuple[int, int, int] | None, float]] = []
    for t0, t1 in zip(ts_sorted[:-1], ts_sorted[1:], strict=True):
        if t1 - t0 <= 0:
            continue
        pm = a + 0.5 * (t0 + t1) * d
        v = tuple(int(np.floor(c)) for c in pm)
        ins = all(0 <= v[i] < shape[i] for i in range(3))
        out.append((v if ins else None, (t1 - t0) * total))
    return out


def line_of_sight_clear(occupied: np.ndarray, voxel_m: float, a_m, b_m) -> np.ndarray:
    """(M,) bool: every piece of each segment lies inside the grid and in a free voxel.

    Outside the grid counts as blocked (the world does not say what is there), as in the env's rule.
    """
    flat, length = segment_voxels(a_m, b_m, occupied.shape, voxel_m)
    real = length > 0
    outside = real & (flat < 0)
    occ = occupied.reshape(-1)[np.maximum(flat, 0)] & (flat >= 0)
    return ~(outside | occ).any(axis=1)
