"""SwarmScanEnv's step kernels compiled with numba: one loop over rows in machine code.

The numpy step (`SwarmScanEnv(kernel="numpy")`) spends its time in many small array operations
over all rows (each a pass through memory plus Python's call overhead); these kernels do the same
work row by row in one compiled pass each. They are integer and byte work only (beam voxels,
windows, the separation test): every float of the step (batteries, rewards, `vec`) stays in numpy,
so both kernels give the same bits, which `tests/env/test_swarm_kernels.py` checks step for step.

Layouts are the env's (see `env/pool.py`): padded flat offsets, row r = pair r % K of world r // K,
the observation map a flat uint8 buffer with a spare byte at `spare_at` for "no voxel".

numba is optional (`pip install numba`, in the `swarm` and `test` extras): `available()` says
whether these kernels can run; compiled code is cached beside this module (`cache=True`).
"""

from __future__ import annotations

import numpy as np

try:
    from numba import njit
except ImportError:  # pragma: no cover - the numpy kernel runs instead
    njit = None


def available() -> bool:
    """Whether numba is importable (the compiled kernels can run)."""
    return njit is not None


def _jit(fn):
    return njit(cache=True, nogil=True, boundscheck=False)(fn) if njit is not None else fn


@_jit
def separation_blocks(
    leader,
    follower,
    bearing,
    actions,
    move_ok,
    orbit_ok,
    present,
    kk,
    sep_sq,
    near_sq,
    delta,
    turn,
    formation,
    out,
):
    """out[r] (R,) bool: row r's move or orbit would end closer than the separation to another pair.

    Against every UAV of the world's other `present` pairs: where it is and where it is moving
    (its move or orbit as proposed, before this test). Pairs whose leaders are `near_sq` or more
    apart (squared) cannot meet and are skipped.
    """
    n_rows = leader.shape[0]
    prop = np.empty((n_rows, 2, 3), dtype=np.int64)
    for r in range(n_rows):
        a = actions[r]
        b = bearing[r]
        if orbit_ok[r]:
            b = (b + turn[a]) % 8
        for c in range(3):
            lc = leader[r, c] + (delta[a, c] if move_ok[r] else 0)
            prop[r, 0, c] = lc
            prop[r, 1, c] = lc + formation[b, c]
    for r in range(n_rows):
        out[r] = False
        if not (move_ok[r] or orbit_ok[r]):
            continue
        w0 = (r // kk) * kk
        for q in range(w0, w0 + kk):
            if q == r or not present[q]:
                continue
            d0 = leader[r, 0] - leader[q, 0]
            d1 = leader[r, 1] - leader[q, 1]
            d2 = leader[r, 2] - leader[q, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 >= near_sq:
                continue
            for i in range(2):
                for j in range(4):
                    if j == 0:
                        o0, o1, o2 = leader[q, 0], leader[q, 1], leader[q, 2]
                    elif j == 1:
                        o0, o1, o2 = follower[q, 0], follower[q, 1], follower[q, 2]
                    else:
                        o0, o1, o2 = prop[q, j - 2, 0], prop[q, j - 2, 1], prop[q, j - 2, 2]
                    e0 = prop[r, i, 0] - o0
                    e1 = prop[r, i, 1] - o1
                    e2 = prop[r, i, 2] - o2
                    if e0 * e0 + e1 * e1 + e2 * e2 < sep_sq:
                        out[r] = True
            if out[r]:
                break


@_jit
def measure(
    rows,
    skip,
    bearing,
    lflat,
    leader,
    row_wbase,
    row_mbase,
    row_world,
    beam_clear,
    line_flat,
    line_valid,
    line_vox,
    meas_flat,
    meas_count,
    block_of_voxel,
    nb,
    unmeasured,
    count,
    hit_row,
    hit_vox,
):
    """Mark the clear beams of `rows` measured, in row order (a voxel two rows measure in one call
    counts for the first); returns the number of hits written to hit_row / hit_vox (global rows,
    voxel n, e, u). count[i]: the new voxels of rows[i]. `unmeasured` (N * (nb + 1),) loses 1.0
    per new voxel in its coarse block."""
    nh = 0
    n_line = line_flat.shape[1]
    for i in range(rows.shape[0]):
        r = rows[i]
        count[i] = 0
        if skip[i]:
            continue
        b = bearing[r]
        lf = lflat[r]
        if (beam_clear[row_wbase[r] + lf] >> b) & 1 == 0:
            continue
        wr = row_world[r]
        for j in range(n_line):
            if not line_valid[b, j]:
                continue
            local = lf + line_flat[b, j]
            cell = row_mbase[r] + local
            if meas_flat[cell]:
                continue
            meas_flat[cell] = True
            count[i] += 1
            meas_count[wr] += 1
            if nb:
                unmeasured[wr * (nb + 1) + block_of_voxel[local]] -= 1.0
            hit_row[nh] = r
            for c in range(3):
                hit_vox[nh, c] = leader[r, c] + line_vox[b, j, c]
            nh += 1
    return nh


@_jit
def build_windows(
    rows, lflat, row_wbase, row_mbase, occ_flat, meas_flat, corner, s0, s1, w, map_flat, map_base
):
    """Obstacle and measured channels of `rows` (byte copies of W x W window rows of W voxels)."""
    w2 = w * w
    w3 = w2 * w
    for i in range(rows.shape[0]):
        r = rows[i]
        start = lflat[r] - corner
        ob = row_wbase[r] + start
        mb = row_mbase[r] + start
        dst = map_base[r]
        for a in range(w):
            for b in range(w):
                src = a * s0 + b * s1
                o = dst + (a * w + b) * w
                for c in range(w):
                    map_flat[o + c] = occ_flat[ob + src + c]
                    map_flat[o + w3 + c] = meas_flat[mb + src + c]


@_jit
def _face(src, src_base, dst, dst_base, axis, face, w, s0, s1):
    """Copy one face (W x W voxels) of a window from the padded map `src` into the obs channel."""
    for i in range(w):
        for j in range(w):
            if axis == 0:
                dst[dst_base + (face * w + i) * w + j] = src[src_base + face * s0 + i * s1 + j]
            elif axis == 1:
                dst[dst_base + (i * w + face) * w + j] = src[src_base + i * s0 + face * s1 + j]
            else:
                dst[dst_base + (i * w + j) * w + face] = src[src_base + i * s0 + j * s1 + face]


@_jit
def update_obs(
    acted,
    window_code,
    face_axis,
    face_at,
    lflat,
    win_lflat,
    leader,
    follower,
    bearing,
    live,
    row_wbase,
    row_mbase,
    row_world,
    occ_flat,
    meas_flat,
    corner,
    s0,
    s1,
    w,
    half,
    map_flat,
    map_base,
    hit_row,
    hit_vox,
    n_hits,
    follower_obs,
    follower_at,
    others_at,
    spare_at,
    kk,
):
    """The step's map update of the rows that `acted`: the windows of `window_code` 1 rebuilt, those
    of code 2 + k (already shifted one voxel by the caller, direction k) given their new face (axis
    face_axis[k], index face_at[k]); then the world's new voxels set in every window they fall in
    (a shifted window holds the last step's), follower and other-pairs channels moved."""
    n_rows = acted.shape[0]
    w3 = w * w * w
    one = np.empty(1, dtype=np.int64)
    for r in range(n_rows):
        code = window_code[r]
        if code == 0:
            continue
        if code == 1:  # a jump (return to launch): rebuild
            one[0] = r
            build_windows(
                one, lflat, row_wbase, row_mbase, occ_flat, meas_flat, corner, s0, s1, w, map_flat, map_base
            )
        else:  # shifted one voxel by the caller: the new face
            start = lflat[r] - corner
            ax, face = face_axis[code - 2], face_at[code - 2]
            _face(occ_flat, row_wbase[r] + start, map_flat, map_base[r], ax, face, w, s0, s1)
            _face(meas_flat, row_mbase[r] + start, map_flat, map_base[r] + w3, ax, face, w, s0, s1)
        win_lflat[r] = lflat[r]
    for i in range(n_hits):
        w0 = row_world[hit_row[i]] * kk
        for q in range(w0, w0 + kk):
            if not acted[q]:
                continue
            r0 = hit_vox[i, 0] - leader[q, 0] + half
            r1 = hit_vox[i, 1] - leader[q, 1] + half
            r2 = hit_vox[i, 2] - leader[q, 2] + half
            if 0 <= r0 < w and 0 <= r1 < w and 0 <= r2 < w:
                map_flat[map_base[q] + w3 + (r0 * w + r1) * w + r2] = 1
    n_other = others_at.shape[1]
    for r in range(n_rows):
        if not acted[r]:
            continue
        map_flat[follower_at[r]] = 0
        at = map_base[r] + 2 * w3 + follower_obs[bearing[r]]
        map_flat[at] = 1
        follower_at[r] = at
        if n_other == 0:
            continue
        for j in range(n_other):
            map_flat[others_at[r, j]] = 0
        w0 = (r // kk) * kk
        j = 0
        for q in range(w0, w0 + kk):
            if q == r:
                continue
            for u in range(2):
                at = spare_at
                if live[q]:
                    if u == 0:
                        r0, r1, r2 = leader[q, 0], leader[q, 1], leader[q, 2]
                    else:
                        r0, r1, r2 = follower[q, 0], follower[q, 1], follower[q, 2]
                    r0 = r0 - leader[r, 0] + half
                    r1 = r1 - leader[r, 1] + half
                    r2 = r2 - leader[r, 2] + half
                    if 0 <= r0 < w and 0 <= r1 < w and 0 <= r2 < w:
                        at = map_base[r] + 3 * w3 + (r0 * w + r1) * w + r2
                map_flat[at] = 1
                others_at[r, j] = at
                j += 1
