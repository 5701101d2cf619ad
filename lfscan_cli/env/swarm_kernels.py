"""SwarmScanEnv's step compiled with numba: one pass over the rows in machine code (`kernel="numba"`).

The numpy step (`kernel="numpy"`) spends its time in many small array operations over all rows,
each a pass through memory plus Python's call overhead; `step` here does the same work row by row.
Its float arithmetic (batteries, the trip home, rewards, `vec`) repeats the numpy kernel's
operations in the same order and precision (float64 math, float32 where numpy stores float32, one
rounding each), so both kernels give the same bits: `tests/env/test_swarm_kernels.py` checks that
step for step (K = 1 .. 4, campaign sorties, both window builders), and through them K = 1 equals
BatchedScanEnv and K = 2, 3 the slow reference (`tests/env/test_swarm.py`).

Layouts are the env's (see `env/pool.py`): padded flat offsets, row r = pair r % K of world r // K,
the observation map a flat uint8 buffer with a spare byte at `spare_at` for "no voxel". A window
whose leader moved one voxel is shifted in place (its two channels as one block; copies through
a scratch buffer, which numba vectorises) and gets the new face from the padded maps.

numba is optional (`pip install numba`; in the `swarm` and `test` extras): `available()` says
whether these kernels can run. Compiled code is cached beside this module (`cache=True`); the
first use in a fresh checkout compiles for about 10-40 s (machine load).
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
    words,
):
    """Mark the clear beams of `rows` measured, in row order (a voxel two rows measure in one call
    counts for the first); returns the number of hits written to hit_row / hit_vox (global rows,
    voxel n, e, u). count[i]: the new voxels of rows[i]. `unmeasured` (N * (nb + 1),) loses 1.0
    per new voxel in its coarse block. `words` (use, pool words, measured words, bit of u, Zp, Yp):
    when used, the measured column words get the new voxels' bits too."""
    use_words, meas_words, bit_of_u, zp = words[0], words[2], words[3], words[4]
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
            if use_words:
                col = cell // zp
                meas_words[col] |= bit_of_u[cell - col * zp]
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
def _u_face(words, wb, bit, yp, w, map_flat, dst):
    """The u face of a window channel from column words: voxel (a, b) is bit `bit` of the word of
    column wb + a * Yp + b (11 words a row: far fewer cache lines than the bytes, a column apart)."""
    for a in range(w):
        for b in range(w):
            map_flat[dst + (a * w + b) * w] = (np.int64(words[wb + a * yp + b]) >> bit) & 1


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
def _hits_and_uavs(
    acted,
    leader,
    follower,
    bearing,
    live,
    row_world,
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
    w,
    half,
):
    """The world's new voxels set in every window of a row that acted (its windows are current but
    for them), its follower voxel and the other pairs' UAVs (still flying) moved."""
    n_rows = acted.shape[0]
    w3 = w * w * w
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


@_jit
def _copy(dst, src):
    """dst[:] = src for two 1-D views of one length (a loop numba vectorises)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@_jit
def _shift_window(map_flat, base, d, s0, s1, w, tmp):
    """Shift a row's two window channels by one voxel for a leader step of flat offset d; returns
    the direction index k (the new face: FACE_AXIS[k], at w - 1 or 0) or -1 when d is no such step.
    The two channels are one block of 2 W^3 bytes: what the shift carries across the channel
    boundary lands on face voxels, which the caller overwrites."""
    w3 = w * w * w
    if d == 1 or d == -1:
        k, sh = 0, 1
    elif d == s1 or d == -s1:
        k, sh = 2, w
    elif d == s0 or d == -s0:
        k, sh = 4, w * w
    else:
        return -1
    n = 2 * w3 - sh
    if d > 0:
        _copy(tmp[:n], map_flat[base + sh : base + sh + n])
        _copy(map_flat[base : base + n], tmp[:n])
        return k
    _copy(tmp[:n], map_flat[base : base + n])
    _copy(map_flat[base + sh : base + sh + n], tmp[:n])
    return k + 1


@_jit
def step(a, st, pool, tab, cfg_f, cfg_i, obs, scratch, words):
    """One whole step of SwarmScanEnv (the numpy kernel's `step` body, row by row); returns whether
    a sortie ended. Argument tuples as `SwarmScanEnv._jit_args` packs them."""
    (
        leader,
        follower,
        bearing,
        home,
        home_flat,
        lflat,
        battery,
        rtl,
        step_idx,
        live,
        acted,
        row_wbase,
        row_mbase,
        row_world,
        world_idx,
        meas_flat,
        meas_count,
        unmeasured,
        ep_reward,
        ep_coll,
        ep_bound,
        ep_sep,
        reward,
        terminated,
        truncated,
        depleted_out,
        returned_out,
    ) = st
    code, beam_clear, occ_flat, block_of_voxel, free_count, block_inv_volume = pool
    (
        delta_flat,
        formation_flat,
        move_boundary,
        move_collision,
        move_free,
        is_move,
        is_orbit,
        orbit_dir,
        arc_flat,
        line_flat,
        line_valid,
        line_vox,
        follower_obs,
        delta_vox,
        bearing_step,
        formation,
        step_drain,
        arc_cost,
        rates,
        inv_shape,
        inv_shape_m1,
    ) = tab
    r_scan, r_collision, r_boundary, r_battery = cfg_f[0], cfg_f[1], cfg_f[2], cfg_f[3]
    r_energy, r_return, r_separation, reserve, inv_diag = cfg_f[4], cfg_f[5], cfg_f[6], cfg_f[7], cfg_f[8]
    kk, max_steps, sep_sq, near_sq, nb = cfg_i[0], cfg_i[1], cfg_i[2], cfg_i[3], cfg_i[4]
    w, half, corner, s0, s1, spare_at = cfg_i[5], cfg_i[6], cfg_i[7], cfg_i[8], cfg_i[9], cfg_i[10]
    lay_bat, lay_hot, lay_home, lay_dist, lay_pos = cfg_i[11], cfg_i[12], cfg_i[13], cfg_i[14], cfg_i[15]
    lay_step, lay_margin, lay_cov, lay_coarse = cfg_i[16], cfg_i[17], cfg_i[18], cfg_i[19]
    map_flat, map_base, win_lflat, follower_at, others_at, vec = obs
    move_ok, orbit_ok, is_ret, n_col, n_bound, sep, drain, new_vox, hit_row, hit_vox, tmp, rows_all = scratch
    n_rows = a.shape[0]
    inv_max_steps = 1.0 / max_steps

    # Moves and orbits (idle rows: nothing happens).
    for r in range(n_rows):
        acted[r] = live[r]
        move_ok[r] = orbit_ok[r] = is_ret[r] = False
        n_col[r] = n_bound[r] = 0
        if not live[r]:
            continue
        ar = a[r]
        b = bearing[r]
        wb = row_wbase[r]
        nxt = lflat[r] + delta_flat[ar]
        pc = (code[wb + nxt] << 2) | code[wb + nxt + formation_flat[b]]
        n_bound[r] = move_boundary[pc]
        n_col[r] = move_collision[pc]
        move_ok[r] = move_free[pc] and is_move[ar]
        if is_orbit[ar]:
            blocked = False
            outside = False
            for j in range(arc_flat.shape[2]):
                c = code[wb + lflat[r] + arc_flat[b, orbit_dir[ar], j]]
                blocked |= c != 0
                outside |= (c & 2) != 0
            orbit_ok[r] = not blocked
            if outside:
                n_bound[r] += 1
            elif blocked:
                n_col[r] += 1
        is_ret[r] = ar == 8
    if kk > 1:
        present = np.empty(n_rows, dtype=np.bool_)
        for r in range(n_rows):
            present[r] = live[r] and not is_ret[r]
        separation_blocks(
            leader,
            follower,
            bearing,
            a,
            move_ok,
            orbit_ok,
            present,
            kk,
            sep_sq,
            near_sq,
            delta_vox,
            bearing_step,
            formation,
            sep,
        )
    # Batteries and motion.
    for r in range(n_rows):
        if kk > 1 and sep[r]:
            move_ok[r] = orbit_ok[r] = False
        if not live[r]:
            drain[r, 0] = drain[r, 1] = 0.0
            continue
        ar = a[r]
        b = bearing[r]
        if is_ret[r]:
            drain[r, 0], drain[r, 1] = rtl[r, 0], rtl[r, 1]
        else:
            happened = 1 if (move_ok[r] or orbit_ok[r]) else 0
            drain[r, 0] = step_drain[ar * 2 + happened, 0]
            drain[r, 1] = step_drain[ar * 2 + happened, 1]
            if is_orbit[ar] and happened:
                drain[r, 1] += arc_cost[b, orbit_dir[ar]]
        if is_ret[r]:
            for c in range(3):
                leader[r, c] = home[r, c]
            lflat[r] = home_flat[r]
        elif move_ok[r]:
            for c in range(3):
                leader[r, c] += delta_vox[ar, c]
            lflat[r] += delta_flat[ar]
        if orbit_ok[r]:
            b = (b + bearing_step[ar]) % 8
            bearing[r] = b
        for c in range(3):
            follower[r, c] = leader[r, c] + formation[b, c]
        battery[r, 0] = battery[r, 0] - np.float32(drain[r, 0])
        battery[r, 1] = battery[r, 1] - np.float32(drain[r, 1])
    # Beams, in row order (a voxel two pairs measure counts for the first).
    skip = np.empty(n_rows, dtype=np.bool_)
    for r in range(n_rows):
        skip[r] = is_ret[r] or not live[r]
    n_hits = measure(
        rows_all,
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
        new_vox,
        hit_row,
        hit_vox,
        words,
    )
    # Depletion, reward, episode ends.
    any_ended = False
    for r in range(n_rows):
        d0 = home[r, 0] - leader[r, 0]
        d1 = home[r, 1] - leader[r, 1]
        d2 = home[r, 2] - leader[r, 2]
        horiz = np.sqrt(np.float64(d0 * d0 + d1 * d1))
        up = np.float64(max(d2, 0))
        down = np.float64(max(-d2, 0))
        for u in range(2):
            rtl[r, u] = horiz * rates[u, 0] + up * rates[u, 1] + down * rates[u, 2]
        n_dep = 0
        for u in range(2):
            need = 0.0 if is_ret[r] else rtl[r, u] + reserve
            if np.float64(battery[r, u]) < need:
                n_dep += 1
            if battery[r, u] < np.float32(0.0):
                battery[r, u] = np.float32(0.0)
        depleted_out[r] = False
        returned_out[r] = False
        terminated[r] = False
        truncated[r] = False
        if not live[r]:
            reward[r] = np.float32(0.0)
            continue
        dep = n_dep > 0
        rew = (
            r_scan * np.float64(new_vox[r])
            - r_collision * np.float64(n_col[r])
            - r_boundary * np.float64(n_bound[r])
            - r_battery * np.float64(n_dep)
            - r_energy * (drain[r, 0] + drain[r, 1])
            + r_return * (1.0 if (is_ret[r] and not dep) else 0.0)
        )
        if kk > 1:
            rew = rew - r_separation * (1.0 if sep[r] else 0.0)
            if sep[r]:
                ep_sep[r] += 1
        reward[r] = np.float32(rew)
        ep_reward[r] += rew
        ep_coll[r] += n_col[r]
        ep_bound[r] += n_bound[r]
        step_idx[r] += 1
        depleted_out[r] = dep
        returned_out[r] = is_ret[r] and not dep
        terminated[r] = is_ret[r] or dep
        truncated[r] = not terminated[r] and step_idx[r] >= max_steps
        if terminated[r] or truncated[r]:
            live[r] = False
            any_ended = True
    # The observation of the rows that acted.
    w3 = w * w * w
    one = np.empty(1, dtype=np.int64)
    for r in range(n_rows):
        if not acted[r] or lflat[r] == win_lflat[r]:
            continue
        k = -1
        if win_lflat[r] >= 0:
            k = _shift_window(map_flat, map_base[r], lflat[r] - win_lflat[r], s0, s1, w, tmp)
        if k < 0:
            one[0] = r
            build_windows(
                one, lflat, row_wbase, row_mbase, occ_flat, meas_flat, corner, s0, s1, w, map_flat, map_base
            )
        else:
            start = lflat[r] - corner
            ax = 2 - k // 2
            face = w - 1 if k % 2 == 0 else 0
            if ax == 2 and words[0]:
                zp, yp = words[4], words[5]
                col = start // zp
                bit = start - col * zp + face
                # A world's padded grid is P / Zp columns: its first word is at its base // Zp.
                _u_face(words[1], row_wbase[r] // zp + col, bit, yp, w, map_flat, map_base[r] + face)
                _u_face(words[2], row_mbase[r] // zp + col, bit, yp, w, map_flat, map_base[r] + w3 + face)
            else:
                _face(occ_flat, row_wbase[r] + start, map_flat, map_base[r], ax, face, w, s0, s1)
                _face(meas_flat, row_mbase[r] + start, map_flat, map_base[r] + w3, ax, face, w, s0, s1)
        win_lflat[r] = lflat[r]
    _hits_and_uavs(
        acted,
        leader,
        follower,
        bearing,
        live,
        row_world,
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
        w,
        half,
    )
    # vec: BatchedScanEnv's float operations (float64 math, one rounding to float32).
    for r in range(n_rows):
        if not acted[r]:
            continue
        wr = row_world[r]
        v = vec[r]
        v[lay_bat] = battery[r, 0]
        v[lay_bat + 1] = battery[r, 1]
        for j in range(8):
            v[lay_hot + j] = 0.0
        v[lay_hot + bearing[r]] = 1.0
        d0 = home[r, 0] - leader[r, 0]
        d1 = home[r, 1] - leader[r, 1]
        d2 = home[r, 2] - leader[r, 2]
        v[lay_home] = np.float32(np.float64(d0) * inv_shape[0])
        v[lay_home + 1] = np.float32(np.float64(d1) * inv_shape[1])
        v[lay_home + 2] = np.float32(np.float64(d2) * inv_shape[2])
        v[lay_dist] = np.float32(np.sqrt(np.float64(d0 * d0 + d1 * d1 + d2 * d2)) * inv_diag)
        for c in range(3):
            v[lay_pos + c] = np.float32(np.float64(leader[r, c]) * inv_shape_m1[c])
        v[lay_step] = np.float32(min(np.float64(step_idx[r]) * inv_max_steps, 1.0))
        for u in range(2):
            m = np.float64(battery[r, u]) - rtl[r, u]
            v[lay_margin + u] = np.float32(min(max(m, -1.0), 1.0))
        v[lay_cov] = np.float32(np.float64(meas_count[wr]) / np.float64(free_count[world_idx[wr]]))
        for j in range(nb):
            v[lay_coarse + j] = np.float32(unmeasured[wr * (nb + 1) + j] * block_inv_volume[j])
    return any_ended
