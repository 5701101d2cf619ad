"""Step kernels that BatchedScanEnv and SwarmScanEnv share: the motion rule, the row reductions.

Row reductions: a row of a few bool or uint8 flags (a pair's arc voxel codes, beam flags, two
batteries) viewed as one machine word: "any set" is one compare and "how many set" one multiply,
instead of a numpy reduction along a short axis (which costs a loop per row).
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env.pool import OUTSIDE, StepTables

_WORD = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def row_any(flags: np.ndarray) -> np.ndarray:
    """(K, L) bool (or 0/1 uint8) C-contiguous -> (K,) bool: any True per row."""
    dt = _WORD.get(flags.shape[1])
    if dt is None:
        return flags.any(axis=1)
    return flags.view(dt).reshape(-1) != 0


def row_counts(flags: np.ndarray) -> np.ndarray:
    """(K, L) bool C-contiguous -> (K,) int64 number of True per row."""
    dt = _WORD.get(flags.shape[1])
    if dt is None:
        return flags.sum(axis=1)
    # Each byte of a row's word is 0 or 1; the multiply adds them all into the top byte.
    words = flags.view(dt).reshape(-1)
    shift = 8 * (flags.shape[1] - 1)
    return ((words * dt(0x0101010101010101 & np.iinfo(dt).max)) >> dt(shift)).astype(np.int64)


def motion(st: StepTables, code: np.ndarray, world_base: np.ndarray, leader_flat: np.ndarray, bearing, a):
    """What each pair's action would do, from the voxel codes of the pool (`WorldPool.voxel_code`).

    Returns (leader_next, boundary, collision, move_ok, orbit_ok), each (N,): the leader's padded
    flat offset after a translation, the boundary hits and collisions the action counts, whether
    the move or the orbit can happen. Moves: both UAVs translate; blocked if either would leave the
    grid or hit an obstacle (not a move: zero displacement onto the pair's own free voxels, so
    nothing counts). Orbit: the follower's whole arc must be inside and free.
    """
    leader_next = leader_flat + st.delta_flat[a]
    at = world_base + leader_next
    pair_code = code[at] << np.uint8(2)
    pair_code |= code[at + st.formation_flat[bearing]]
    boundary = st.move_boundary[pair_code]
    collision = st.move_collision[pair_code]
    move_ok = st.move_free[pair_code] & st.is_move[a]
    is_orbit = st.is_orbit[a]
    arc_code = code[(world_base + leader_flat)[:, None] + st.arc_flat[bearing, st.orbit_dir[a]]]
    arc_blocked = row_any(arc_code)  # outside or occupied
    arc_outside = row_any(arc_code & np.uint8(OUTSIDE))
    orbit_ok = is_orbit & ~arc_blocked
    boundary += is_orbit & arc_outside
    collision += is_orbit & ~arc_outside & arc_blocked
    return leader_next, boundary, collision, move_ok, orbit_ok
