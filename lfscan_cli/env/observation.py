"""Observation layout, the pure `build_observation` and `valid_action_mask`.

These functions take a ScanState (any N, e.g. N = 1 built by the flight loop from real positions) and
need no environment object (the battery rules are in `env/battery.py`, the geometry and cost tables
in `env/tables.py`). The batched env computes the same quantities with faster incremental
buffers; tests check that both agree.

Observation (a dict):
- `map`: (N, C, W, W, W) uint8 in {0, 1}, window of edge W = window_vox centred on the leader, axes
  (channel, n, e, u); window cell (i, j, k) is voxel leader + (i, j, k) - W // 2. Channels
  (`MAP_CHANNELS`): 0 obstacle (occupied, or outside the grid), 1 measured, 2 follower.
- `vec`: (N, F) float32 in [-1, 1]; `vec_layout(config)` names the slices: batteries (leader,
  follower), bearing one-hot (8), home offset (home - leader) / grid size per axis, distance home /
  grid diagonal, leader position / (size - 1), step / max_steps, battery margin after flying home
  (leader, follower, clipped to [-1, 1]), coverage so far, and then (if `coarse_blocks` is on) the
  fraction of each coarse block's voxels that are free and not yet measured (n-major order), and then
  (only with `[gas] observe`) the gas features of `lfscan_cli/gas/envplume.py` (`gas_obs_size`).
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX, NUM_ACTIONS, RETURN
from lfscan_cli.env.battery import rtl_cost_frac, rtl_cost_frac_from_rates
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.tables import Tables, make_tables
from lfscan_cli.world.geometry import NUM_BEARINGS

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
        ("gas", gas_obs_size(config)),
    ]
    out: dict[str, slice] = {}
    i = 0
    for n, k in names:
        out[n] = slice(i, i + k)
        i += k
    return out


def vec_size(config: EnvConfig) -> int:
    """F, the length of the `vec` observation."""
    return 21 + coarse_block_count(config) + gas_obs_size(config)


def gas_obs_size(config: EnvConfig) -> int:
    """Gas features at the end of `vec` (0 unless `[gas] observe`: then `gas/envplume.py`)."""
    if config.gas is None or not config.gas.observe:
        return 0
    from lfscan_cli.gas.envplume import gas_obs_size as size

    return size(config)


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


def _free_at(occupied: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """occupied (N, X, Y, Z), pts (N, ..., 3) -> (N, ...) bool: inside the grid and free."""
    shape = np.asarray(occupied.shape[1:])
    inside = np.all((pts >= 0) & (pts < shape), axis=-1)
    c = np.clip(pts, 0, shape - 1)
    rows = np.arange(occupied.shape[0]).reshape((-1,) + (1,) * (pts.ndim - 2))
    return inside & ~occupied[rows, c[..., 0], c[..., 1], c[..., 2]]


def build_observation(
    state: ScanState, config: EnvConfig, gas_features: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The observation dict for every pair of `state` (see the module docstring); fresh arrays.

    `gas_features` (N, gas_obs_size): the gas part of `vec`, needed when the config observes gas (they
    come from the beams, which a ScanState does not hold); EnvError without them."""
    ng = gas_obs_size(config)
    if ng and (gas_features is None or np.shape(gas_features) != (state.num, ng)):
        from lfscan_cli.errors import EnvError

        raise EnvError(
            f"this config observes gas ([gas] observe): build_observation needs gas_features of shape "
            f"({state.num}, {ng}) from the live beams"
        )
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
    margin = state.battery_frac - rtl_cost_frac_from_rates(state.leader_vox, state.home_vox, t.rates)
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
    if ng:
        vec[:, lay["gas"]] = gas_features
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
    "gas_obs_size",
    "make_tables",
    "rtl_cost_frac",
    "valid_action_mask",
    "vec_layout",
    "vec_size",
]
