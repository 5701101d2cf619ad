"""Voxel geometry: 3D Bresenham lines, formation offsets, orbit arcs and the measurement rule.

All indices are voxel indices (n, e, u) (north, east, up), int64.

Line definition (`bresenham3d`): for a segment a -> b with d = b - a and L = max|d_k|, the line has
L + 1 voxels; voxel i (0..L) is `c + sign(d) * floor((2 i |d| + L) / (2 L))` (exact integer
arithmetic, i.e. i |d_k| / L rounded half up), computed from the canonical start c = the
lexicographically smaller endpoint. Walking from the canonical start makes the line exactly symmetric:
`bresenham3d(b, a) == bresenham3d(a, b)[::-1]`, so a beam measures the same voxels whichever UAV is
at which end. It is the classic Bresenham line (26-connected, one step per voxel along the driving axis,
both endpoints included) with ties broken towards the far endpoint.
"""

from __future__ import annotations

import math

import numpy as np

# Bearing index b in 0..7: 0 = north, steps of 45 degrees clockwise (1 = north-east, 2 = east, ...).
# Unit direction per bearing as (dn, de) in {-1, 0, 1}.
BEARING_OFFSETS = np.array(
    [[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]],
    dtype=np.int64,
)
NUM_BEARINGS = 8


def bresenham3d(a, b) -> np.ndarray:
    """Voxels (K, 3) int64 of the 3D line from voxel `a` to voxel `b`, both included, K = max|b-a|+1.

    See the module docstring for the exact definition (rounding, symmetry).
    """
    a = np.asarray(a, dtype=np.int64).reshape(3)
    b = np.asarray(b, dtype=np.int64).reshape(3)
    swap = tuple(b.tolist()) < tuple(a.tolist())
    c, o = (b, a) if swap else (a, b)
    d = o - c
    ad = np.abs(d)
    length = int(ad.max())
    if length == 0:
        return a[None, :].copy()
    i = np.arange(length + 1, dtype=np.int64)[:, None]
    pts = c[None, :] + np.sign(d)[None, :] * ((2 * i * ad[None, :] + length) // (2 * length))
    return pts[::-1].copy() if swap else pts


def bresenham3d_batch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `bresenham3d` for M segments.

    a, b: (M, 3) int. Returns `idx` (M, Lmax, 3) int64 and `length` (M,) int64 where row m holds the
    line of segment m in `idx[m, :length[m]]` (same voxels and order as `bresenham3d(a[m], b[m])`) and
    the padding `idx[m, length[m]:]` repeats the end point b[m], so an all-free test over the padded
    row gives the same answer as over the line itself.
    """
    a = np.asarray(a, dtype=np.int64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.int64).reshape(-1, 3)
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape, got {a.shape} and {b.shape}")
    m = a.shape[0]
    if m == 0:
        return np.zeros((0, 1, 3), dtype=np.int64), np.zeros((0,), dtype=np.int64)
    # Lexicographic b < a, row-wise.
    swap = (b[:, 0] < a[:, 0]) | (
        (b[:, 0] == a[:, 0]) & ((b[:, 1] < a[:, 1]) | ((b[:, 1] == a[:, 1]) & (b[:, 2] < a[:, 2])))
    )
    c = np.where(swap[:, None], b, a)
    d = np.where(swap[:, None], a, b) - c
    ad = np.abs(d)
    steps = ad.max(axis=1)
    lmax = int(steps.max()) + 1
    j = np.minimum(np.arange(lmax, dtype=np.int64)[None, :], steps[:, None])
    t = np.where(swap[:, None], steps[:, None] - j, j)
    safe = np.maximum(steps, 1)[:, None, None]
    idx = c[:, None, :] + np.sign(d)[:, None, :] * (
        (2 * t[:, :, None] * ad[:, None, :] + steps[:, None, None]) // (2 * safe)
    )
    return idx, steps + 1


def formation_offset_vox(bearing_idx, spacing_vox: int) -> tuple[np.ndarray, np.ndarray]:
    """Follower offset (dn, de) in voxels from the leader at bearing index(es) `bearing_idx`.

    Cardinal bearings (0, 2, 4, 6) are `spacing_vox` voxels straight out. Diagonals use
    `round(spacing_vox / sqrt(2))` voxels on each axis (rounded half up, at least 1), so the pair's
    distance stays close to the spacing (spacing 3 -> (2, 2), 2.83 voxels) rather than growing to
    spacing * sqrt(2). The follower is always at the leader's altitude (du = 0).
    """
    b = np.asarray(bearing_idx, dtype=np.int64) % NUM_BEARINGS
    s = int(spacing_vox)
    diag = max(1, int(math.floor(s / math.sqrt(2.0) + 0.5)))
    scale = np.where(b % 2 == 0, s, diag)
    off = BEARING_OFFSETS[b] * scale[..., None]
    return off[..., 0], off[..., 1]


def formation_offsets_table(spacing_vox: int) -> np.ndarray:
    """(8, 3) int64: follower offset (dn, de, 0) from the leader for each bearing index."""
    dn, de = formation_offset_vox(np.arange(NUM_BEARINGS), spacing_vox)
    return np.stack([dn, de, np.zeros_like(dn)], axis=1)


def orbit_arc_offsets(bearing_from: int, direction: int, spacing_vox: int) -> np.ndarray:
    """(K, 3) int64: the follower's path voxels relative to the leader for one orbit step.

    The follower flies the circular arc from its formation position at `bearing_from` to the one at
    `bearing_from + direction` (direction +1 = clockwise, -1 = counter-clockwise; 45 degrees), at the
    leader's altitude. The arc is sampled finely, each sample rounded to its voxel, consecutive
    duplicates dropped and any gap bridged with a Bresenham line, so the path is 8-connected in the
    horizontal plane and starts and ends exactly at the two formation positions.
    """
    if direction not in (1, -1):
        raise ValueError(
            f"orbit direction must be +1 (clockwise) or -1 (counter-clockwise), got {direction!r}"
        )
    b0 = int(bearing_from) % NUM_BEARINGS
    b1 = (b0 + direction) % NUM_BEARINGS
    table = formation_offsets_table(spacing_vox)
    p0, p1 = table[b0], table[b1]
    r0 = float(np.hypot(p0[0], p0[1]))
    r1 = float(np.hypot(p1[0], p1[1]))
    th0 = b0 * math.pi / 4.0
    th1 = th0 + direction * math.pi / 4.0
    samples = 64
    pts: list[tuple[int, int, int]] = [tuple(p0.tolist())]
    for k in range(1, samples):
        f = k / samples
        r = r0 + (r1 - r0) * f
        th = th0 + (th1 - th0) * f
        q = (int(math.floor(r * math.cos(th) + 0.5)), int(math.floor(r * math.sin(th) + 0.5)), 0)
        pts.append(q)
    pts.append(tuple(p1.tolist()))
    path: list[tuple[int, int, int]] = [pts[0]]
    for q in pts[1:]:
        last = path[-1]
        if q == last:
            continue
        if max(abs(q[0] - last[0]), abs(q[1] - last[1])) > 1:
            seg = bresenham3d(np.array(last), np.array(q))
            # bresenham3d is symmetric, so its first row is `last` in either order.
            path.extend(tuple(v) for v in seg[1:].tolist())
        else:
            path.append(q)
    # The leader's own voxel is never on an arc of radius >= 1 (cannot happen for spacing >= 1).
    return np.asarray(path, dtype=np.int64)


def orbit_arc_vox(leader_vox, bearing_from: int, direction: int, spacing_vox: int) -> np.ndarray:
    """(K, 3) int64: the follower's path voxels (absolute) along the orbit arc around `leader_vox`.

    First row = follower at `bearing_from`, last row = follower at `bearing_from + direction`.
    """
    leader = np.asarray(leader_vox, dtype=np.int64).reshape(3)
    return leader[None, :] + orbit_arc_offsets(bearing_from, direction, spacing_vox)


def orbit_arc_length_vox(bearing_from: int, direction: int, spacing_vox: int) -> float:
    """Length of the follower's 45-degree orbit arc, in voxel edges (mean radius x pi/4)."""
    table = formation_offsets_table(spacing_vox)
    b0 = int(bearing_from) % NUM_BEARINGS
    b1 = (b0 + direction) % NUM_BEARINGS
    r0 = float(np.hypot(*table[b0][:2]))
    r1 = float(np.hypot(*table[b1][:2]))
    return 0.5 * (r0 + r1) * math.pi / 4.0


def _free_mask(occupied: np.ndarray, pts: np.ndarray) -> np.ndarray:
    shape = np.asarray(occupied.shape)
    inside = np.all((pts >= 0) & (pts < shape), axis=-1)
    clipped = np.clip(pts, 0, shape - 1)
    return inside & ~occupied[clipped[..., 0], clipped[..., 1], clipped[..., 2]]


def line_is_clear(occupied: np.ndarray, a, b) -> bool:
    """Whether every voxel of the line a -> b is inside the grid and free (DESIGN.md's measurement rule)."""
    return bool(_free_mask(occupied, bresenham3d(a, b)).all())


def measured_line(occupied: np.ndarray, a, b) -> np.ndarray:
    """Voxels (K, 3) the beam a -> b measures: the whole line if it is clear, otherwise none (0, 3)."""
    pts = bresenham3d(a, b)
    if _free_mask(occupied, pts).all():
        return pts
    return np.zeros((0, 3), dtype=np.int64)


def measured_line_batch(occupied: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched measurement rule on one world: (idx (M, Lmax, 3), clear (M,) bool).

    `idx` as from `bresenham3d_batch` (padding repeats the end point); `clear[m]` says whether line m
    is measured.
    """
    idx, _ = bresenham3d_batch(a, b)
    return idx, np.asarray(_free_mask(occupied, idx).all(axis=1))
