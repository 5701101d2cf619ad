"""Observation layout, the pure `build_observation`, `valid_action_mask` and the battery/RTL model.

These functions take a ScanState (any N, e.g. N = 1 built by the flight loop from real positions) and
need no environment object. The batched env computes the same quantities with faster incremental
buffers; tests check that both agree.

Observation (a dict):
- `map`: (N, C, W, W, W) uint8 in {0, 1}, window of edge W = window_vox centred on the leader, axes
  (channel, n, e, u); window cell (i, j, k) is voxel leader + (i, j, k) - W // 2. Channels
  (`MAP_CHANNELS`): 0 obstacle (occupied, or outside the grid), 1 measured, 2 follower.
- `vec`: (N, F) float32 in [-1, 1]; `vec_layout(config)` names the slices: batteries (leader,
  follower), bearing one-hot (8), home offset (home - leader) / grid size per axis, distance home /
  grid diagonal, leader position / (size - 1), step / max_steps, battery margin after flying home
  (leader, follower, clipped to [-1, 1]), coverage so far, and then (if `coarse_blocks` is on) the
  fraction of each coarse block's voxels that are free and not yet measured (n-major order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX, NUM_ACTIONS, RETURN
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.state import ScanState
from lfscan_cli.world.geometry import (
    NUM_BEARINGS,
    bresenham3d,
    formation_offsets_table,
    orbit_arc_length_vox,
    orbit_arc_offsets,
)

MAP_CHANNELS = ("obstacle", "measured", "follower")


def vec_layout(config: EnvConfig) -> dict[str, slice]:
    """Name -> slice of the `vec` observation features."""
    names = [
        ("battery", 2),
        ("bearing_onehot", NUM_BEARINGS),
        ("home_offset", 3),
        ("home_dist", 1),
        ("position", 3),
        ("step_frac", 1),
        ("battery_margin", 2),
        ("coverage", 1),
        ("coarse_unmeasured", coarse_block_count(config)),
    ]
    out: dict[str, slice] = {}
    i = 0
    for n, k in names:
        out[n] = slice(i, i + k)
        i += k
    return out


def vec_size(config: EnvConfig) -> int:
    """F, the length of the `vec` observation."""
    return 21 + coarse_block_count(config)


def coarse_block_count(config: EnvConfig) -> int:
    """Number of coarse global-map blocks (0 when off)."""
    b = config.coarse_blocks
    return int(b[0] * b[1] * b[2]) if b[0] > 0 else 0


def coarse_block_edges(config: EnvConfig) -> tuple[int, int, int]:
    """Block edge (voxels) per axis: ceil(size / blocks); the last block of an axis may be smaller."""
    shape = config.world.shape
    return tuple(-(-s // b) for s, b in zip(shape, config.coarse_blocks, strict=True))  # type: ignore[return-value]


def coarse_block_index(config: EnvConfig) -> np.ndarray:
    """(X, Y, Z) int64: coarse block id (n-major) of every voxel."""
    shape = config.world.shape
    bn, be, bu = config.coarse_blocks
    en, ee, eu = coarse_block_edges(config)
    n = np.arange(shape[0]) // en
    e = np.arange(shape[1]) // ee
    u = np.arange(shape[2]) // eu
    return (n[:, None, None] * be + e[None, :, None]) * bu + u[None, None, :]


@dataclass(frozen=True)
class Tables:
    """Per-config constants shared by the env and the pure functions (offsets, costs)."""

    formation: np.ndarray
    """(8, 3) int64 follower offset from the leader per bearing."""
    line_offsets: np.ndarray
    """(8, K) -> (8, K, 3) int64 beam voxels relative to the leader per bearing, padded with the end point."""
    line_valid: np.ndarray
    """(8, K) bool: which entries of line_offsets are real (not padding)."""
    arc_offsets: np.ndarray
    """(8, 2, Ka, 3) int64 follower orbit path relative to the leader per bearing and direction (cw, ccw)."""
    arc_cost_frac: np.ndarray
    """(8, 2) float64 follower battery for that orbit step."""
    move_cost_frac: np.ndarray
    """(2, 9) float64 leader/follower battery per action when the move happens (no hover)."""
    hover_frac: np.ndarray
    """(2,) float64 leader/follower battery per step."""
    rates: np.ndarray
    """(2, 3) float64 per UAV: horizontal, climb, descend battery per voxel (for the trip home)."""


def make_tables(config: EnvConfig) -> Tables:
    """Precompute the formation, beam and orbit geometry and the cost tables for `config` (cached)."""
    key = (
        config.spacing_vox,
        config.follower_horizontal_frac_per_vox,
        config.leader_horizontal_frac_per_vox,
        config.leader_climb_frac_per_vox,
        config.leader_descend_frac_per_vox,
        config.follower_climb_frac_per_vox,
        config.follower_descend_frac_per_vox,
        config.leader_hover_frac_per_step,
        config.follower_hover_frac_per_step,
    )
    hit = _TABLES.get(key)
    if hit is None:
        hit = _TABLES[key] = _make_tables(config)
    return hit


_TABLES: dict[tuple, Tables] = {}


def _make_tables(config: EnvConfig) -> Tables:
    s = config.spacing_vox
    form = formation_offsets_table(s)
    lines = [bresenham3d(np.zeros(3, dtype=np.int64), form[b]) for b in range(NUM_BEARINGS)]
    k = max(len(x) for x in lines)
    line_offsets = np.zeros((NUM_BEARINGS, k, 3), dtype=np.int64)
    line_valid = np.zeros((NUM_BEARINGS, k), dtype=bool)
    for b, ln in enumerate(lines):
        line_offsets[b, : len(ln)] = ln
        line_offsets[b, len(ln) :] = ln[-1]
        line_valid[b, : len(ln)] = True
    arcs = [[orbit_arc_offsets(b, d, s) for d in (1, -1)] for b in range(NUM_BEARINGS)]
    ka = max(len(a) for row in arcs for a in row)
    arc_offsets = np.zeros((NUM_BEARINGS, 2, ka, 3), dtype=np.int64)
    arc_cost = np.zeros((NUM_BEARINGS, 2), dtype=np.float64)
    for b in range(NUM_BEARINGS):
        for j, d in enumerate((1, -1)):
            a = arcs[b][j]
            arc_offsets[b, j, : len(a)] = a
            arc_offsets[b, j, len(a) :] = a[-1]
            arc_cost[b, j] = orbit_arc_length_vox(b, d, s) * config.follower_horizontal_frac_per_vox
    rates = np.array(
        [
            [
                config.leader_horizontal_frac_per_vox,
                config.leader_climb_frac_per_vox,
                config.leader_descend_frac_per_vox,
            ],
            [
                config.follower_horizontal_frac_per_vox,
                config.follower_climb_frac_per_vox,
                config.follower_descend_frac_per_vox,
            ],
        ],
        dtype=np.float64,
    )
    move = np.zeros((2, NUM_ACTIONS), dtype=np.float64)
    for u in range(2):
        move[u, 0:4] = rates[u, 0]
        move[u, 4] = rates[u, 1]
        move[u, 5] = rates[u, 2]
    hover = np.array([config.leader_hover_frac_per_step, config.follower_hover_frac_per_step])
    for arr in (form, line_offsets, line_valid, arc_offsets, arc_cost, move, hover, rates):
        arr.setflags(write=False)
    return Tables(form, line_offsets, line_valid, arc_offsets, arc_cost, move, hover, rates)


def rtl_cost_frac(leader_vox: np.ndarray, home_vox: np.ndarray, config: EnvConfig) -> np.ndarray:
    """(N, 2) float64: leader and follower battery needed to fly home from here.

    Return to launch flies the pair in formation straight back until the leader is over its launch
    voxel, so both UAVs travel the leader's displacement: horizontal distance (Euclidean, voxels) times
    each UAV's horizontal rate, plus the height change times its climb or descend rate.
    """
    return _rtl_cost(np.asarray(leader_vox), np.asarray(home_vox), make_tables(config).rates)


def _rtl_cost(leader_vox: np.ndarray, home_vox: np.ndarray, rates: np.ndarray) -> np.ndarray:
    d = home_vox - leader_vox
    horiz = np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).astype(np.float64))
    up = np.maximum(d[:, 2], 0).astype(np.float64)
    down = np.maximum(-d[:, 2], 0).astype(np.float64)
    return (
        horiz[:, None] * rates[None, :, 0]
        + up[:, None] * rates[None, :, 1]
        + down[:, None] * rates[None, :, 2]
    )


def _free_at(occupied: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """occupied (N, X, Y, Z), pts (N, ..., 3) -> (N, ...) bool: inside the grid and free."""
    shape = np.asarray(occupied.shape[1:])
    inside = np.all((pts >= 0) & (pts < shape), axis=-1)
    c = np.clip(pts, 0, shape - 1)
    rows = np.arange(occupied.shape[0]).reshape((-1,) + (1,) * (pts.ndim - 2))
    return inside & ~occupied[rows, c[..., 0], c[..., 1], c[..., 2]]


def build_observation(state: ScanState, config: EnvConfig) -> dict[str, np.ndarray]:
    """The observation dict for every pair of `state` (see the module docstring); fresh arrays."""
    n = state.num
    w = config.window_vox
    h = w // 2
    shape = np.asarray(state.occupied.shape[1:])
    if tuple(shape.tolist()) != config.world.shape:
        raise ValueError(f"state grid {tuple(shape.tolist())} does not match config {config.world.shape}")
    occ = np.pad(state.occupied, ((0, 0), (h, h), (h, h), (h, h)), constant_values=True)
    meas = np.pad(state.measured, ((0, 0), (h, h), (h, h), (h, h)), constant_values=False)
    out_map = np.zeros((n, len(MAP_CHANNELS), w, w, w), dtype=np.uint8)
    for i in range(n):  # the pure function is for small N (flight: N = 1) and for tests
        ln, le, lu = (int(v) for v in state.leader_vox[i])
        out_map[i, 0] = occ[i, ln : ln + w, le : le + w, lu : lu + w]
        out_map[i, 1] = meas[i, ln : ln + w, le : le + w, lu : lu + w]
        f = state.follower_vox[i] - state.leader_vox[i] + h
        if np.all((f >= 0) & (f < w)):
            out_map[i, 2, f[0], f[1], f[2]] = 1
    vec = np.zeros((n, vec_size(config)), dtype=np.float32)
    lay = vec_layout(config)
    t = make_tables(config)
    vec[:, lay["battery"]] = state.battery_frac
    vec[np.arange(n), lay["bearing_onehot"].start + state.bearing_idx % NUM_BEARINGS] = 1.0
    d = (state.home_vox - state.leader_vox).astype(np.float64)
    vec[:, lay["home_offset"]] = d / shape
    vec[:, lay["home_dist"]] = (np.sqrt((d * d).sum(axis=1)) / np.sqrt((shape * shape).sum()))[:, None]
    vec[:, lay["position"]] = state.leader_vox / np.maximum(shape - 1, 1)
    vec[:, lay["step_frac"]] = np.minimum(state.step_idx / config.max_steps, 1.0)[:, None]
    margin = state.battery_frac - _rtl_cost(state.leader_vox, state.home_vox, t.rates)
    vec[:, lay["battery_margin"]] = np.clip(margin, -1.0, 1.0)
    free = ~state.occupied
    free_n = free.reshape(n, -1).sum(axis=1)
    meas_free = (state.measured & free).reshape(n, -1).sum(axis=1)
    vec[:, lay["coverage"]] = (meas_free / np.maximum(free_n, 1))[:, None]
    nb = coarse_block_count(config)
    if nb:
        blk = coarse_block_index(config).reshape(-1)
        vol = np.bincount(blk, minlength=nb).astype(np.float64)
        unm = (free & ~state.measured).reshape(n, -1)
        for i in range(n):
            vec[i, lay["coarse_unmeasured"]] = np.bincount(blk, weights=unm[i], minlength=nb) / vol
    return {"map": out_map, "vec": vec}


def valid_action_mask(state: ScanState, config: EnvConfig) -> np.ndarray:
    """(N, 9) bool: actions that would not be blocked (no UAV into an obstacle or out of the grid).

    Moves need both UAVs' next voxels free and inside the grid; an orbit needs its whole arc free and
    inside; RETURN is always valid. Battery is not considered (a valid move may still deplete).
    """
    t = make_tables(config)
    n = state.num
    mask = np.ones((n, NUM_ACTIONS), dtype=bool)
    for a in range(6):
        d = ACTION_DELTA_VOX[a]
        mask[:, a] = (
            _free_at(state.occupied, (state.leader_vox + d)[:, None, :])[:, 0]
            & _free_at(state.occupied, (state.follower_vox + d)[:, None, :])[:, 0]
        )
    b = state.bearing_idx % NUM_BEARINGS
    for j, a in enumerate((6, 7)):
        arc = state.leader_vox[:, None, :] + t.arc_offsets[b, j]
        mask[:, a] = _free_at(state.occupied, arc).all(axis=1)
    mask[:, RETURN] = True
    return mask


__all__ = [
    "ACTION_BEARING_STEP",
    "MAP_CHANNELS",
    "Tables",
    "build_observation",
    "coarse_block_count",
    "coarse_block_index",
    "make_tables",
    "rtl_cost_frac",
    "valid_action_mask",
    "vec_layout",
    "vec_size",
]
