"""The batched leader-follower scan environment: N pairs in numpy arrays, no Python loop over pairs."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX, NUM_ACTIONS, RETURN
from lfscan_cli.env.battery import rtl_cost_frac_from_rates, step_drain_frac
from lfscan_cli.env.config import (
    ENV_VERSION,
    MAX_POOL_VOXELS,
    EnvConfig,
    config_for_world,
    pool_padded_voxels,
)
from lfscan_cli.env.observation import (
    MAP_CHANNELS,
    coarse_block_count,
    coarse_block_index,
    vec_layout,
    vec_size,
)
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.tables import make_tables
from lfscan_cli.errors import ConfigError, EnvError, LfscanError
from lfscan_cli.world.geometry import NUM_BEARINGS
from lfscan_cli.world.grid import World, generate_world

_STAT_DTYPES = {
    "env_idx": np.int64,
    "world_idx": np.int64,
    "coverage": np.float64,
    "reward": np.float64,
    "steps": np.int64,
    "collisions": np.int64,
    "boundary_hits": np.int64,
    "battery_leader": np.float64,
    "battery_follower": np.float64,
    "depleted": np.bool_,
    "returned_home": np.bool_,
    "truncated": np.bool_,
    "measured_vox": np.int64,
}
EPISODE_STAT_KEYS = tuple(_STAT_DTYPES)

_WORLD_CACHE: dict[tuple, World] = {}
_WORLD_CACHE_MAX = 4096
_POOL_CACHE: dict[str, dict] = {}
_WIN_CHUNK = 128  # pairs per chunk of the window build (see _alloc)
_V16 = np.dtype((np.void, 16))  # alignment 1, so it may sit at any byte offset of the map buffer


def world_pool(config: EnvConfig) -> list[World]:
    """The worlds episodes draw from: generate_world(config.world, world_seed + k), k < pool size.

    Worlds are cached per process (they are read-only), so many envs with one config share them.
    With `procedural = False` the pool is the single world `world_seed`.
    """
    count = config.world_pool_size if config.procedural else 1
    padded = pool_padded_voxels(config)
    if count * padded > MAX_POOL_VOXELS:
        # Checked before generating: the env holds about 5 bytes per padded voxel of every pool world.
        raise ConfigError(
            f"env.world_pool_size ({count}) x {padded:,} padded voxels per world is more than "
            f"{MAX_POOL_VOXELS:,}; use fewer or smaller worlds"
        )
    wkey = repr(dataclasses.astuple(config.world))
    out = []
    for k in range(count):
        key = (wkey, config.world_seed + k)
        w = _WORLD_CACHE.get(key)
        if w is None:
            if len(_WORLD_CACHE) >= _WORLD_CACHE_MAX:
                _WORLD_CACHE.clear()
            w = _WORLD_CACHE[key] = generate_world(config.world, config.world_seed + k)
            w.occupied.setflags(write=False)
        out.append(w)
    return out


_G = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_J = np.uint64(0xD1B54A32D192ED03)
_OCCUPIED, _OUTSIDE = 1, 2  # voxel codes of _pool_code (0 = free)
_DRAWS = np.array([0, 1], dtype=np.uint64)  # reset draws: world, spawn


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic; bit-exact on every machine)."""
    z = x + _G
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def _uniform(keys: np.ndarray, episodes: np.ndarray, draw) -> np.ndarray:
    """Counter-based uniform [0, 1) per (env key, episode, draw index).

    `draw` an int, or an array of draw indices: then (len(keys), len(draw)), all in one pass.
    """
    if not np.isscalar(draw):
        keys, episodes, draw = keys[:, None], episodes[:, None], np.asarray(draw, dtype=np.uint64)
    else:
        draw = np.uint64(draw)
    z = _splitmix64(keys ^ _splitmix64(episodes * _J + draw))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def env_keys(seed: int, num_envs: int) -> np.ndarray:
    """(num_envs,) uint64 stream keys: env i of a batch seeded s uses the key of seed s + i."""
    base = np.uint64(int(seed) % (1 << 64))
    return _splitmix64(np.arange(num_envs, dtype=np.uint64) + base)


class BatchedScanEnv:
    """N leader-follower pairs scanning voxel worlds, stepped together (lfscan/LeaderFollowerScan-v0).

    Actions (per pair, int in 0..8, see `lfscan_cli.env.actions`): north, south, east, west, up, down
    (the pair translates one voxel), orbit clockwise / counter-clockwise (the follower flies the 45 deg
    arc around the hovering leader), return to launch (ends the episode).

    Observation: dict `map` (N, 3, W, W, W) uint8 {0, 1} (channels obstacle - outside the grid counts
    as obstacle -, measured, follower; window centred on the leader) and `vec` (N, F) float32 in
    [-1, 1] (batteries, bearing one-hot, home offset and distance, position, step fraction, battery
    margin after flying home, coverage, coarse unmeasured map); see `lfscan_cli.env.observation`.
    `observation_space` / `action_space` are the batched gymnasium spaces,
    `single_observation_space` / `single_action_space` those of one pair.

    Dynamics and reward per step (weights in EnvConfig):
    - A move is blocked (both UAVs stay) if either UAV would leave the grid (a boundary hit per such
      UAV) or enter an occupied voxel (a collision per such UAV). An orbit is blocked if any voxel of
      the follower's arc is outside (boundary hit) or occupied (collision).
    - After the step, the beam line leader -> follower (3D Bresenham, endpoints included) measures its
      voxels if every one of them is free and inside the grid.
    - Batteries: every step but return costs each UAV its hover rate; a move that happens adds that
      UAV's horizontal / climb / descend rate; an orbit that happens adds the follower's arc length
      times its horizontal rate. Return to launch costs each UAV the trip home (`rtl_cost_frac`).
    - reward = r_scan * new voxels - r_collision * collisions - r_boundary * boundary hits
      - r_battery * depleted UAVs - r_energy * battery drained (both UAVs) + r_return * safe return.
    Episode end: terminated on return to launch or when a UAV's battery is below its cost home plus
    the reserve (depleted); truncated at `max_steps`.

    Auto-reset: a pair whose episode ended this step is reset at once; the obs returned for it is the
    first obs of its next episode (gymnasium's SAME_STEP mode). Its terminal obs is in `final_obs`
    (rows where `final_mask`), its metrics are queued for `pop_episode_stats()`.

    Randomness: only at resets (world draw, spawn), from counter-based per-pair streams: pair i of a
    batch seeded s behaves exactly like a single env seeded s + i (gymnasium's SyncVectorEnv seeding
    convention), which is what makes batched == N single envs testable. `reset(seed=None)` continues
    the streams. Worlds come from `world_pool(config)` (seeded by `config.world_seed`, not by the env
    seed), or the fixed `world` / `worlds` given.

    Buffers: `step` and `reset` return the same preallocated arrays every time (overwritten by the next
    call; copy what you keep, and do not write into them: `step` updates parts of them in place from
    the previous step's contents, `reset` rewrites them whole). `state` is a ScanState of live views
    of the env's arrays.

    Version history: v0 (this) - first release.
    """

    version = ENV_VERSION

    def __init__(
        self,
        config: EnvConfig | None = None,
        num_envs: int = 1,
        seed: int | None = None,
        world: World | None = None,
        *,
        worlds: Sequence[World] | None = None,
    ) -> None:
        cfg = config if config is not None else EnvConfig()
        if not isinstance(cfg, EnvConfig):
            raise EnvError(f"config must be an EnvConfig, got {type(cfg).__name__}")
        if not isinstance(num_envs, int | np.integer) or int(num_envs) < 1:
            raise EnvError(f"num_envs must be a positive integer, got {num_envs!r}")
        if world is not None and worlds is not None:
            raise EnvError("give either world or worlds, not both")
        pool = [world] if world is not None else (list(worlds) if worlds is not None else None)
        if pool is not None:
            if not pool or not all(isinstance(w, World) for w in pool):
                raise EnvError("worlds must be a non-empty sequence of World")
            shapes = {w.shape for w in pool}
            if len(shapes) != 1:
                raise EnvError(f"all worlds must have one shape, got {sorted(shapes)}")
            cfg = config_for_world(cfg, pool[0])
        else:
            try:
                pool = world_pool(cfg)
            except LfscanError as e:
                raise EnvError(f"cannot generate the world pool: {e}") from None
        self.config = cfg
        self.num_envs = n = int(num_envs)
        self.worlds = pool
        self._procedural = cfg.procedural and len(pool) > 1
        self._tables = make_tables(cfg)
        self._build_pool(
            pool, None if (world is not None or worlds is not None) else repr(dataclasses.astuple(cfg))
        )
        self._alloc(n)
        self._make_spaces()
        self._seed = seed
        self._seeded = False

    # --- construction -----------------------------------------------------------------------------

    def _build_pool(self, pool: list[World], cache_key: str | None) -> None:
        # Pool arrays are read-only, so envs with one config share them (a SyncVectorEnv of 1024
        # single envs would otherwise hold 1024 copies of the pool).
        hit = _POOL_CACHE.get(cache_key) if cache_key is not None else None
        if hit is not None:
            self.__dict__.update(hit)
            return
        before = set(self.__dict__)
        self._build_pool_arrays(pool)
        for k in set(self.__dict__) - before:
            v = self.__dict__[k]
            if isinstance(v, np.ndarray) and v.flags.writeable:
                v.setflags(write=False)  # shared between envs: never written after the build
        if cache_key is not None:
            if len(_POOL_CACHE) >= 8:
                _POOL_CACHE.clear()
            _POOL_CACHE[cache_key] = {k: v for k, v in self.__dict__.items() if k not in before}

    def _build_pool_arrays(self, pool: list[World]) -> None:
        cfg = self.config
        w = cfg.window_vox
        h = self._h = w // 2
        x, y, z = self._shape = cfg.world.shape
        xp, yp, zp = self._pshape = (x + 2 * h, y + 2 * h, z + 2 * h)
        self._strides = np.array([yp * zp, zp, 1], dtype=np.int64)
        self._psize = p = xp * yp * zp
        m = len(pool)
        occ_pad = np.ones((m, xp, yp, zp), dtype=np.uint8)
        occ_pad[:, h : h + x, h : h + y, h : h + z] = np.stack([wd.occupied for wd in pool])
        self._pool_occ = np.stack([wd.occupied for wd in pool]).astype(bool)
        self._pool_occ_flat = occ_pad.reshape(-1)
        outside = np.ones((xp, yp, zp), dtype=bool)
        outside[h : h + x, h : h + y, h : h + z] = False
        # Per padded voxel of each world: 0 free, _OCCUPIED (inside the grid), _OUTSIDE.
        self._pool_code = np.where(outside, np.uint8(_OUTSIDE), occ_pad.astype(np.uint8)).reshape(-1)
        self._pool_free = np.array([wd.free_count for wd in pool], dtype=np.int64)
        if np.any(self._pool_free == 0):
            raise EnvError("a world has no free voxel")
        # Window views: element q is the W^3 window whose min corner is at padded flat offset q.
        s0, s1 = int(self._strides[0]), int(self._strides[1])
        self._corner = h * (s0 + s1 + 1)
        span = (w - 1) * (s0 + s1 + 1) + 1
        self._win_occ = np.lib.stride_tricks.as_strided(
            self._pool_occ_flat, shape=(m * p - span + 1, w, w, w), strides=(1, s0, s1, 1), writeable=False
        )
        # The window gather is the hot spot: a byte gather of W x W rows from arrays that do not fit
        # in the cache is slow. So each padded (n, e) column is also packed into one word (bit u set =
        # occupied / measured); a window is then W x W words, shifted by the window's lowest u and
        # expanded to bytes through a lookup table of all W-bit patterns (small, cache resident).
        # uint32 words while the padded column fits (half the memory traffic of int64).
        self._bits_dtype = np.uint32 if zp <= 32 else (np.int64 if zp <= 63 else None)
        # w <= 13 keeps the lookup table small; 16 - w <= w^3 is what _write_obs's 16-byte rows need.
        self._use_bits = self._bits_dtype is not None and w <= 13 and 16 - w <= w**3
        if self._use_bits:
            bd = self._bits_dtype
            weights = np.ones(1, dtype=bd) << np.arange(zp, dtype=bd)
            self._bit_of_u = weights
            self._pool_bits = (occ_pad.astype(bd) * weights).sum(axis=3, dtype=bd).reshape(-1)
            self._win_pool_bits = _row_words(self._pool_bits, w)
            self._row_step = np.arange(w, dtype=np.int64) * yp  # column step from one window row to the next
            pat = np.arange(1 << w, dtype=np.int64)
            # Row of the table = the W bytes of a W-bit pattern plus zero padding to 16 bytes: np.take
            # copies 16-byte items with a fixed-size copy, W-byte items with a memmove each (2-3x slower).
            lut16 = np.zeros((1 << w, 16), dtype=np.uint8)
            lut16[:, :w] = (pat[:, None] >> np.arange(w)[None, :]) & 1
            self._bits_lut16 = lut16.view(_V16).reshape(-1)
            self._bits_mask = np.array((1 << w) - 1, dtype=bd)
        # Coarse map: block id per padded flat offset (outside -> a dummy block nb).
        nb = self._nb = coarse_block_count(cfg)
        if nb:
            bidx = np.full((xp, yp, zp), nb, dtype=np.int64)
            bidx[h : h + x, h : h + y, h : h + z] = coarse_block_index(cfg)
            self._block_flat = bidx.reshape(-1)
            vol = np.bincount(coarse_block_index(cfg).reshape(-1), minlength=nb).astype(np.float64)
            self._block_inv_vol = (1.0 / vol).astype(np.float64)
            blk = coarse_block_index(cfg).reshape(-1)
            self._pool_block_free = np.stack(
                [np.bincount(blk, weights=(~wd.occupied).reshape(-1), minlength=nb) for wd in pool]
            )
        # Spawn candidates per world: leader 0..spawn_max_agl_vox above the column top, follower free.
        t = self._tables
        cands, starts, counts = [], [], []
        total = 0
        for wd in pool:
            c = _spawn_candidates(wd, cfg.spawn_max_agl_vox, t.formation)
            if len(c) == 0:
                raise EnvError(
                    "a world has no spawn point (free leader voxel with a free formation position)"
                )
            cands.append(c)
            starts.append(total)
            counts.append(len(c))
            total += len(c)
        self._cand = np.concatenate(cands)
        # Per candidate what a reset sets: leader (n, e, u), bearing, follower (n, e, u), leader flat.
        cl = self._cand[:, :3]
        self._cand_spawn = np.concatenate(
            [
                self._cand,
                cl + t.formation[self._cand[:, 3]],
                ((cl + h) @ self._strides)[:, None],
            ],
            axis=1,
        )
        self._cand_start = np.array(starts, dtype=np.int64)
        self._cand_count = np.array(counts, dtype=np.int64)
        # Flat offset tables.
        st = self._strides
        self._delta_flat = ACTION_DELTA_VOX @ st
        # Outcome of a move by the pair's two voxel codes (leader << 2 | follower).
        lc, fc = np.arange(16) >> 2, np.arange(16) & 3
        self._move_boundary = ((lc == _OUTSIDE).astype(np.int64) + (fc == _OUTSIDE)).astype(np.int64)
        self._move_collision = ((lc == _OCCUPIED).astype(np.int64) + (fc == _OCCUPIED)).astype(np.int64)
        self._move_free = (lc == 0) & (fc == 0)
        acts = np.arange(NUM_ACTIONS)
        # Per (action, whether the move happens): the pair's displacement.
        self._move_delta = (ACTION_DELTA_VOX[:, None, :] * np.array([0, 1])[None, :, None]).reshape(-1, 3)
        self._act_move = acts < 6
        self._act_orbit = (acts == 6) | (acts == 7)
        self._act_dir = (acts == 7).astype(np.int64)  # orbit direction index (cw 0, ccw 1)
        self._form_flat = t.formation @ st
        arc = t.arc_offsets @ st
        ka = arc.shape[2]
        # Padded (repeats of the end voxel) to 1, 2, 4 or 8 voxels: "any voxel blocked" is then one
        # word compare per pair instead of a reduction.
        kap = next(q for q in (1, 2, 4, 8, ka) if q >= ka)
        self._arc_flat = np.concatenate([arc, np.repeat(arc[:, :, -1:], kap - ka, axis=2)], axis=2)
        # Beam lines padded to 1, 2, 4 or 8 entries (repeats of the end point, marked invalid), so that
        # a pair's row of beam flags is one word: counting them is then a multiply, not a reduction.
        line = t.line_offsets @ st
        k = line.shape[1]
        kp = next(q for q in (1, 2, 4, 8, k) if q >= k)
        self._line_flat = np.concatenate([line, np.repeat(line[:, -1:], kp - k, axis=1)], axis=1)
        self._line_valid = np.concatenate(
            [t.line_valid, np.zeros((NUM_BEARINGS, kp - k), dtype=bool)], axis=1
        )
        # Offset in a pair's obs["map"] of each beam voxel (measured channel; the beam is in the window).
        lo = t.line_offsets + h
        lo = (lo[..., 0] * w + lo[..., 1]) * w + lo[..., 2] + w**3
        self._line_obs = np.concatenate([lo, np.repeat(lo[:, -1:], kp - k, axis=1)], axis=1)
        # Whether the beam is clear depends on the world only: bit b of _beam_ok[world * P + q] is set
        # when every beam voxel from padded flat offset q at bearing b is inside the grid and free.
        occ2 = occ_pad.reshape(m, p).astype(bool)
        beam_ok = np.zeros((m, p), dtype=np.uint8)
        for b in range(NUM_BEARINGS):
            good = np.ones((m, p), dtype=bool)
            for off in np.unique(line[b]):
                good &= ~_shifted(occ2, int(off))
            beam_ok |= good.astype(np.uint8) << np.uint8(b)
        self._beam_ok = beam_ok.reshape(-1)
        f = t.formation + h
        # Flat offset of the follower's voxel within the follower channel, per bearing.
        self._follower_pos = ((f[:, 0] * w + f[:, 1]) * w + f[:, 2]).astype(np.int64)
        self._bearings = np.arange(NUM_BEARINGS, dtype=np.int64)
        shp = np.asarray(self._shape, dtype=np.float64)
        self._inv_shape = 1.0 / shp
        self._inv_shape_m1 = 1.0 / np.maximum(shp - 1.0, 1.0)
        self._inv_diag = 1.0 / float(np.sqrt((shp * shp).sum()))

    def _alloc(self, n: int) -> None:
        cfg = self.config
        w = cfg.window_vox
        x, y, z = self._shape
        h = self._h
        p = self._psize
        c = len(MAP_CHANNELS)
        f = vec_size(cfg)
        self._occ = np.zeros((n, x, y, z), dtype=bool)
        self._meas_pad = np.zeros((n, *self._pshape), dtype=bool)
        self._meas = self._meas_pad[:, h : h + x, h : h + y, h : h + z]
        self._meas_flat = self._meas_pad.reshape(-1)
        self._battery_start = np.asarray(cfg.battery_start_frac, dtype=np.float32)
        s0, s1 = int(self._strides[0]), int(self._strides[1])
        span = (w - 1) * (s0 + s1 + 1) + 1
        self._win_meas = np.lib.stride_tricks.as_strided(
            self._meas_flat.view(np.uint8),
            shape=(n * p - span + 1, w, w, w),
            strides=(1, s0, s1, 1),
            writeable=False,
        )
        self._env_base = np.arange(n, dtype=np.int64) * p
        if self._use_bits:
            xp, yp = self._pshape[0], self._pshape[1]
            self._meas_bits: np.ndarray | None = np.zeros((n, xp, yp), dtype=self._bits_dtype)
            self._bits_flat = self._meas_bits.reshape(-1)
            self._win_bits = _row_words(self._bits_flat, w)
            self._bits_env_base = np.arange(n, dtype=np.int64) * (xp * yp)
        else:
            self._meas_bits = None
        self._rows = np.arange(n, dtype=np.int64)
        self.leader_vox = np.zeros((n, 3), dtype=np.int64)
        self.follower_vox = np.zeros((n, 3), dtype=np.int64)
        self.bearing_idx = np.zeros((n,), dtype=np.int64)
        self.home_vox = np.zeros((n, 3), dtype=np.int64)
        self.battery_frac = np.ones((n, 2), dtype=np.float32)
        self.step_idx = np.zeros((n,), dtype=np.int64)
        self.world_idx = np.zeros((n,), dtype=np.int64)
        self._lflat = np.zeros((n,), dtype=np.int64)
        self._rtl = np.zeros((n, 2), dtype=np.float64)
        self._meas_count = np.zeros((n,), dtype=np.int64)
        self._unmeasured = np.zeros((n, max(self._nb, 1) + 1), dtype=np.float64)
        self._ep_reward = np.zeros((n,), dtype=np.float64)
        self._ep_coll = np.zeros((n,), dtype=np.int64)
        self._ep_bound = np.zeros((n,), dtype=np.int64)
        self._keys = np.zeros((n,), dtype=np.uint64)
        self._episode = np.zeros((n,), dtype=np.uint64)
        self.obs: dict[str, np.ndarray] = {
            "map": np.zeros((n, c, w, w, w), dtype=np.uint8),
            "vec": np.zeros((n, f), dtype=np.float32),
        }
        self._map3 = self.obs["map"].reshape(n, c, w * w * w)
        self._map_flat = self.obs["map"].reshape(-1)
        # Flat offset in obs["map"] of each pair's follower channel.
        self._follower_base = np.arange(n, dtype=np.int64) * (c * w**3) + 2 * w**3
        # Where in obs["map"] the follower voxel of each pair was last set (step clears just that).
        self._follower_at = self._follower_base.copy()
        # Window corner (leader's padded flat offset) each pair's obs windows were last built for.
        self._obs_lflat = np.full((n,), -1, dtype=np.int64)
        self._vec_row_base = np.arange(n, dtype=np.int64) * f
        self._map_base = np.arange(n, dtype=np.int64) * (c * w**3)
        if self._use_bits:
            # The window is built in chunks of pairs so that its temporaries stay in the core's cache
            # (for all 1024 pairs at once they are 6 MB, and step time grows with the traffic).
            self._win_chunk = c = min(n, _WIN_CHUNK)
            self._win_idx = np.empty((c, 2, w * w), dtype=np.int64)
            self._win_rows16 = np.empty((c, 2 * w * w), dtype=_V16)
            # The obstacle and measured channels of a pair are 2 W^2 rows of W bytes, row r at byte
            # r * W of the pair. Seen as 16-byte items at stride W, each row written carries 16 - W
            # zero bytes into the next row, which the copy (in row order) overwrites next; the last
            # row's spill lands in the follower channel, which _write_obs rewrites afterwards (and
            # 16 - W <= W^3 keeps the last pair's spill inside the buffer; np.ndarray checks that).
            self._win_dst = np.ndarray(
                shape=(n, 2 * w * w),
                dtype=_V16,
                buffer=self.obs["map"],
                offset=0,
                strides=(self.obs["map"].strides[0], w),
            )
        self.final_obs: dict[str, np.ndarray] = {
            "map": np.zeros_like(self.obs["map"]),
            "vec": np.zeros_like(self.obs["vec"]),
        }
        self.final_mask = np.zeros((n,), dtype=bool)
        self.reward = np.zeros((n,), dtype=np.float32)
        self.terminated = np.zeros((n,), dtype=bool)
        self.truncated = np.zeros((n,), dtype=bool)
        self._stats: list[dict[str, np.ndarray]] = []
        self._state = ScanState(
            occupied=self._occ,
            measured=self._meas,
            leader_vox=self.leader_vox,
            follower_vox=self.follower_vox,
            bearing_idx=self.bearing_idx,
            home_vox=self.home_vox,
            battery_frac=self.battery_frac,
            step_idx=self.step_idx,
            spacing_vox=cfg.spacing_vox,
        )
        self._lay = vec_layout(cfg)

    def _make_spaces(self) -> None:
        from gymnasium import spaces
        from gymnasium.vector.utils import batch_space

        cfg = self.config
        w = cfg.window_vox
        self.single_observation_space = spaces.Dict(
            {
                "map": spaces.Box(0, 1, shape=(len(MAP_CHANNELS), w, w, w), dtype=np.uint8),
                "vec": spaces.Box(-1.0, 1.0, shape=(vec_size(cfg),), dtype=np.float32),
            }
        )
        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    # --- public API -------------------------------------------------------------------------------

    @property
    def state(self) -> ScanState:
        """Live views of the env's arrays (valid across steps; rows change at auto-reset)."""
        return self._state

    @property
    def free_count(self) -> np.ndarray:
        """(N,) free voxels of each pair's current world."""
        return self._pool_free[self.world_idx]

    @property
    def measured_count(self) -> np.ndarray:
        """(N,) voxels measured so far this episode."""
        return self._meas_count

    def reset(self, *, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start a new episode in every pair; returns the observation buffers.

        `seed` re-seeds (pair i gets stream seed + i); None continues the streams (the first reset uses
        the constructor's seed, or fresh OS entropy when that was None too).
        """
        if seed is not None or not self._seeded:
            s = seed if seed is not None else self._seed
            if s is None:
                s = int(np.random.SeedSequence().entropy) % (1 << 63)  # type: ignore[arg-type]
            if not isinstance(s, int | np.integer) or isinstance(s, bool) or s < 0:
                raise EnvError(f"seed must be a non-negative integer, got {s!r}")
            self._keys[:] = env_keys(int(s), self.num_envs)
            self._episode[:] = 0
            self._seeded = True
        self._stats.clear()
        self.final_mask[:] = False
        self._reset_rows(self._rows)
        self._write_obs(None)
        return self.obs

    def step(self, actions) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """Advance every pair by one action; returns (obs, reward, terminated, truncated) buffers."""
        if not self._seeded:
            raise EnvError("call reset() before step()")
        a = self._check_actions(actions)
        cfg = self.config
        t = self._tables
        code = self._pool_code
        wbase = self.world_idx * self._psize
        lflat = self._lflat
        bearing = self.bearing_idx

        # Moves: both UAVs translate; blocked if either would leave the grid or hit an obstacle.
        # (Not a move: zero displacement onto the pair's own free voxels, so nothing counts.)
        l_new = lflat + self._delta_flat[a]
        wl = wbase + l_new
        pair_code = code[wl] << np.uint8(2)
        pair_code |= code[wl + self._form_flat[bearing]]
        boundary = self._move_boundary[pair_code]
        collision = self._move_collision[pair_code]
        move_ok = self._move_free[pair_code] & self._act_move[a]

        # Orbit: the follower's whole arc must be inside and free.
        is_orbit = self._act_orbit[a]
        dirj = self._act_dir[a]
        arc_code = code[(wbase + lflat)[:, None] + self._arc_flat[bearing, dirj]]
        arc_occ = _row_any(arc_code)  # outside or occupied
        arc_out = _row_any(arc_code & np.uint8(_OUTSIDE))
        orbit_ok = is_orbit & ~arc_occ
        boundary += is_orbit & arc_out
        collision += is_orbit & ~arc_out & arc_occ

        is_ret = a == RETURN
        # Energy: hover every step (not on return), moves and orbits that happen, the trip home on return.
        drain = step_drain_frac(t, a, move_ok | orbit_ok, bearing, self._rtl)
        a_ok = a * 2 + move_ok  # row of the per-(action, move happens) displacement table

        # Apply the motion.
        self.leader_vox += self._move_delta[a_ok]
        np.copyto(self.leader_vox, self.home_vox, where=is_ret[:, None])
        np.copyto(lflat, l_new, where=move_ok)
        if is_ret.any():
            lflat[is_ret] = (self.home_vox[is_ret] + self._h) @ self._strides
        bearing += ACTION_BEARING_STEP[a] * orbit_ok
        bearing %= NUM_BEARINGS
        np.add(self.leader_vox, t.formation[bearing], out=self.follower_vox)
        self.battery_frac -= drain.astype(np.float32)

        # Beam measurement from the new positions (not on return: the pair is flying home).
        new_vox, hits = self._measure(self._rows, wbase, skip=is_ret)

        # Batteries: depleted when below the cost home (plus the reserve); on return, when below zero.
        self._rtl[:] = rtl_cost_frac_from_rates(self.leader_vox, self.home_vox, t.rates)
        need = self._rtl + cfg.battery_reserve_frac
        need[is_ret] = 0.0
        n_depleted = _row_counts(self.battery_frac < need)
        np.maximum(self.battery_frac, 0.0, out=self.battery_frac)
        depleted = n_depleted > 0

        rew = (
            cfg.r_scan * new_vox
            - cfg.r_collision * collision
            - cfg.r_boundary * boundary
            - cfg.r_battery * n_depleted
            - cfg.r_energy * (drain[:, 0] + drain[:, 1])  # = drain.sum(axis=1), two terms
            + cfg.r_return * (is_ret & ~depleted)
        )
        self.reward[:] = rew
        self.step_idx += 1
        np.logical_or(is_ret, depleted, out=self.terminated)
        np.logical_and(~self.terminated, self.step_idx >= cfg.max_steps, out=self.truncated)
        self._ep_reward += rew
        self._ep_coll += collision
        self._ep_bound += boundary

        done = self.terminated | self.truncated
        self._write_obs(None, hits=hits)
        self.final_mask[:] = done
        if done.any():
            rows = np.flatnonzero(done)
            self._record(rows, depleted[rows], (is_ret & ~depleted)[rows])
            self.final_obs["map"][rows] = self.obs["map"][rows]
            self.final_obs["vec"][rows] = self.obs["vec"][rows]
            self._reset_rows(rows)
            self._write_obs(rows)
        return self.obs, self.reward, self.terminated, self.truncated

    def pop_episode_stats(self) -> dict[str, np.ndarray]:
        """Metrics of the episodes finished since the last call (arrays keyed by EPISODE_STAT_KEYS).

        coverage = measured free voxels / free voxels of the world; batteries are what was left;
        returned_home = ended by return to launch without depletion. Order: by finishing step, then env.
        """
        if not self._stats:
            out: dict[str, np.ndarray] = {k: np.zeros((0,), dtype=dt) for k, dt in _STAT_DTYPES.items()}
        else:
            out = {k: np.concatenate([s[k] for s in self._stats]) for k in EPISODE_STAT_KEYS}
        self._stats.clear()
        return out

    def action_masks(self) -> np.ndarray:
        """(N, 9) bool valid-action mask for the current state (see `valid_action_mask`)."""
        occ = self._pool_occ_flat
        wbase = self.world_idx * self._psize
        lflat = self._lflat
        mask = np.ones((self.num_envs, NUM_ACTIONS), dtype=bool)
        ff = lflat + self._form_flat[self.bearing_idx]
        for a in range(6):
            d = self._delta_flat[a]
            mask[:, a] = (occ[wbase + lflat + d] == 0) & (occ[wbase + ff + d] == 0)
        for j in range(2):
            arc = self._arc_flat[self.bearing_idx, j] + lflat[:, None]
            mask[:, 6 + j] = ~occ[wbase[:, None] + arc].any(axis=1)
        return mask

    def place(
        self,
        rows,
        leader_vox,
        bearing_idx,
        *,
        home_vox=None,
        battery_frac=None,
    ) -> dict[str, np.ndarray]:
        """Put pairs `rows` at given voxels (scripted scenarios, tests); returns the updated obs buffers.

        The leader and the follower voxel must be free and inside the grid. The beam measures from the
        new place at once (counted for coverage, no reward), as at a reset. Measured voxels, step counts
        and episode statistics are kept; `home_vox` and `battery_frac` (N_rows, 2) are optional.
        """
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        lv = np.asarray(leader_vox, dtype=np.int64).reshape(len(rows), 3)
        b = np.asarray(bearing_idx, dtype=np.int64).reshape(len(rows)) % NUM_BEARINGS
        fv = lv + self._tables.formation[b]
        for name, v in (("leader", lv), ("follower", fv)):
            inside = np.all((v >= 0) & (v < np.asarray(self._shape)), axis=1)
            c = np.clip(v, 0, np.asarray(self._shape) - 1)
            if not (inside & ~self._occ[rows, c[:, 0], c[:, 1], c[:, 2]]).all():
                raise EnvError(f"cannot place: a {name} voxel is outside the grid or occupied")
        self.leader_vox[rows] = lv
        self.bearing_idx[rows] = b
        self.follower_vox[rows] = fv
        self._lflat[rows] = (lv + self._h) @ self._strides
        if home_vox is not None:
            self.home_vox[rows] = np.asarray(home_vox, dtype=np.int64).reshape(len(rows), 3)
        if battery_frac is not None:
            self.battery_frac[rows] = np.asarray(battery_frac, dtype=np.float32).reshape(len(rows), 2)
        self._rtl[rows] = rtl_cost_frac_from_rates(
            self.leader_vox[rows], self.home_vox[rows], self._tables.rates
        )
        self._measure(rows, self.world_idx[rows] * self._psize)
        self._write_obs(rows)
        return self.obs

    # --- internals --------------------------------------------------------------------------------

    def _check_actions(self, actions) -> np.ndarray:
        try:
            a = np.asarray(actions)
        except (TypeError, ValueError) as e:
            raise EnvError(f"actions must be an integer array: {e}") from None
        if a.shape != (self.num_envs,):
            raise EnvError(f"actions must have shape ({self.num_envs},), got {a.shape}")
        if a.dtype.kind not in "iu":
            raise EnvError(f"actions must be integers, got dtype {a.dtype}")
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi >= NUM_ACTIONS:
            bad = lo if lo < 0 else hi
            raise EnvError(f"action {bad} out of range 0..{NUM_ACTIONS - 1}")
        return a.astype(np.int64, copy=False)

    def _measure(
        self, rows: np.ndarray, wbase: np.ndarray, skip: np.ndarray | None = None
    ) -> tuple[np.ndarray, _Hits | None]:
        """Mark the beam voxels of `rows` measured where the line is clear.

        Returns the new voxels per row and, when `rows` is every pair (a step), where the new voxels
        are (for `_write_obs(hits=...)`; None otherwise).
        """
        b = self.bearing_idx[rows]
        lf = self._lflat[rows]
        clear = (self._beam_ok[wbase + lf] >> b.astype(np.uint8)) & np.uint8(1)
        if skip is not None:
            clear[skip] = 0
        line = self._line_flat[b] + lf[:, None]
        cells = self._env_base[rows, None] + line
        new = np.greater(self._line_valid[b], self._meas_flat[cells])  # valid and not yet measured
        new &= clear.view(bool)[:, None]
        fi = np.flatnonzero(new)
        hit = cells.reshape(-1)[fi]
        self._meas_flat[hit] = True
        if self._meas_bits is not None:
            # Beam lines are horizontal, so the new voxels of one pair lie in distinct columns.
            col = hit // self._pshape[2]
            self._bits_flat[col] |= self._bit_of_u[hit - col * self._pshape[2]]
        count = _row_counts(new)
        self._meas_count[rows] += count
        kp = new.shape[1]
        hits = None
        if rows is self._rows:
            hit_row = fi // kp
            obs_at = self._line_obs[b].reshape(-1)[fi] + self._map_base[hit_row] if self._use_bits else None
            hits = _Hits(hit_row, obs_at, None)
        if self._nb:
            nb1 = self._nb + 1
            blk = self._block_flat[line.reshape(-1)[fi]]
            if hits is not None:
                hits = hits._replace(block=blk)
                # Every pair once: subtract each new voxel from its block in place.
                np.subtract.at(self._unmeasured.reshape(-1), hit_row * nb1 + blk, 1.0)
            else:  # `rows` may repeat (place): one update per listed row, as a fancy assignment does
                ids = (fi // kp) * nb1 + blk
                k = len(rows)
                self._unmeasured[rows] -= np.bincount(ids, minlength=k * nb1).reshape(k, nb1)
        return count, hits

    def _reset_rows(self, rows: np.ndarray) -> None:
        keys = self._keys[rows]
        ep = self._episode[rows]
        if self._procedural:
            u = _uniform(keys, ep, _DRAWS)
            widx = np.minimum((u[:, 0] * len(self.worlds)).astype(np.int64), len(self.worlds) - 1)
            u_spawn = u[:, 1]
        else:
            widx = np.zeros(len(rows), dtype=np.int64)
            u_spawn = _uniform(keys, ep, 1)
        cnt = self._cand_count[widx]
        pick = self._cand_start[widx] + np.minimum((u_spawn * cnt).astype(np.int64), cnt - 1)
        self._episode[rows] += np.uint64(1)
        c = self._cand_spawn[pick]
        self.world_idx[rows] = widx
        self.leader_vox[rows] = c[:, 0:3]
        self.home_vox[rows] = c[:, 0:3]
        self.bearing_idx[rows] = c[:, 3]
        self.follower_vox[rows] = c[:, 4:7]
        self._lflat[rows] = c[:, 7]
        self.battery_frac[rows] = self._battery_start
        self.step_idx[rows] = 0
        self._rtl[rows] = 0.0
        self._occ[rows] = self._pool_occ[widx]
        self._meas_pad[rows] = False
        if self._meas_bits is not None:
            self._meas_bits[rows] = 0
        self._meas_count[rows] = 0
        if self._nb:
            self._unmeasured[rows, : self._nb] = self._pool_block_free[widx]
            self._unmeasured[rows, self._nb] = 0.0
        self._ep_reward[rows] = 0.0
        self._ep_coll[rows] = 0
        self._ep_bound[rows] = 0
        # The beam is on from the start: the spawn line counts for coverage (no reward).
        self._measure(rows, widx * self._psize)

    def _record(self, rows: np.ndarray, depleted: np.ndarray, returned: np.ndarray) -> None:
        self._stats.append(
            {
                "env_idx": rows.copy(),
                "world_idx": self.world_idx[rows].copy(),
                "coverage": self._meas_count[rows] / self._pool_free[self.world_idx[rows]],
                "reward": self._ep_reward[rows].copy(),
                "steps": self.step_idx[rows].copy(),
                "collisions": self._ep_coll[rows].copy(),
                "boundary_hits": self._ep_bound[rows].copy(),
                "battery_leader": self.battery_frac[rows, 0].astype(np.float64),
                "battery_follower": self.battery_frac[rows, 1].astype(np.float64),
                "depleted": depleted.copy(),
                "returned_home": returned.copy(),
                "truncated": self.truncated[rows].copy(),
                "measured_vox": self._meas_count[rows].copy(),
            }
        )

    def _write_obs(self, rows: np.ndarray | None, *, hits: _Hits | None = None) -> None:
        """Fill the observation buffers for `rows` (None = all) from the current state.

        `hits` (all rows, in a step: the step's new voxels from `_measure`): the buffers hold the
        previous step's observation, so the follower channel only needs its old voxel cleared
        (instead of rewriting all W^3 bytes of every pair), and a pair whose window did not move
        (orbit, blocked move) keeps its windows and gets just the new beam voxels (world and measured
        bits change nowhere else).
        """
        vec = self.obs["vec"]
        n = self.num_envs
        step = hits is not None
        if rows is None:
            if step:
                self._map_flat[self._follower_at] = 0
            else:
                self._map3[:, 2] = 0
            if self._use_bits:
                if step:
                    moved = np.flatnonzero(self._lflat != self._obs_lflat)
                    self._build_windows(None if len(moved) == n else moved)
                    self._map_flat[hits.obs_at] = 1  # rebuilt windows have them already
                else:
                    self._build_windows(None)
            else:
                occ, meas = self._windows(self._rows, self._lflat - self._corner)
                self._map3[:, 0] = occ.reshape(n, -1)
                self._map3[:, 1] = meas.reshape(n, -1)
            # After the windows: the last window row's 16-byte item zeroed the channel's first bytes.
            np.add(self._follower_base, self._follower_pos[self.bearing_idx], out=self._follower_at)
            self._map_flat[self._follower_at] = 1
            self._write_vec(vec, slice(None), hits=hits)
            return
        k = len(rows)
        start = self._lflat[rows] - self._corner
        if self._use_bits:
            idx = self._window_index(
                *self._window_words(rows, start), np.empty((k, 2, self._win_idx.shape[2]), dtype=np.int64)
            )
            w = self.config.window_vox
            rows16 = np.take(self._bits_lut16, idx.reshape(k, -1), mode="clip")
            self._map3[rows, :2] = rows16.view(np.uint8).reshape(k, 2, w * w, 16)[..., :w].reshape(k, 2, -1)
            self._obs_lflat[rows] = self._lflat[rows]
        else:
            occ, meas = self._windows(rows, start)
            self._map3[rows, 0] = occ.reshape(k, -1)
            self._map3[rows, 1] = meas.reshape(k, -1)
        self._map3[rows, 2] = 0
        at = self._follower_base[rows] + self._follower_pos[self.bearing_idx[rows]]
        self._follower_at[rows] = at
        self._map_flat[at] = 1
        tmp = np.empty((k, vec.shape[1]), dtype=np.float32)
        self._write_vec(tmp, rows)
        vec[rows] = tmp

    def _build_windows(self, rows: np.ndarray | None) -> None:
        """Write the obstacle and measured channels of `rows` (None = all pairs) into obs["map"]."""
        full = rows is None
        if full:
            rows = self._rows
        k = len(rows)
        gi_occ, gi_meas, u0 = self._window_words(rows, self._lflat[rows] - self._corner)
        c = self._win_chunk
        for s in range(0, k, c):
            e = min(s + c, k)
            idx = self._window_index(gi_occ[s:e], gi_meas[s:e], u0[s:e], self._win_idx[: e - s])
            # Into a contiguous buffer (np.take writes a strided `out` through a temporary anyway),
            # then one strided copy in row order onto the overlapping 16-byte rows of each pair.
            rows16 = self._win_rows16[: e - s]
            np.take(self._bits_lut16, idx.reshape(e - s, -1), out=rows16, mode="clip")
            if full:
                np.copyto(self._win_dst[s:e], rows16)
            else:
                self._win_dst[rows[s:e]] = rows16
        self._obs_lflat[rows] = self._lflat[rows]

    def _windows(self, rows: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle and measured windows (len(rows), W, W, W) uint8 by byte gather (no bit words).

        `start` is the padded flat offset (within a pair's grid) of each window's min corner.
        """
        occ = self._win_occ[self.world_idx[rows] * self._psize + start]
        return occ, self._win_meas[self._env_base[rows] + start]

    def _window_words(self, rows: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corner column of each window in the obstacle and measured word views, and its lowest u.

        `start` as in `_windows`. Row (i, j) of a window is bits u0..u0+W-1 of the word of column
        (corner + i, corner + j).
        """
        zp = self._pshape[2]
        col = start // zp  # padded column n * Yp + e of the window corner
        u0 = (start - col * zp).astype(self._bits_dtype)[:, None]
        ncol = self._pshape[0] * self._pshape[1]
        return self.world_idx[rows] * ncol + col, self._bits_env_base[rows] + col, u0

    def _window_index(self, gi_occ, gi_meas, u0, out: np.ndarray) -> np.ndarray:
        """Into `out` (k, 2, W^2) int64: the W-bit pattern of each window row, obstacle then measured.

        int64, so np.take uses the patterns as they are instead of converting them first.
        """
        k = len(gi_occ)
        bd = self._bits_dtype
        occ_w = self._win_pool_bits[gi_occ[:, None] + self._row_step].view(bd).reshape(k, -1)
        meas_w = self._win_bits[gi_meas[:, None] + self._row_step].view(bd).reshape(k, -1)
        for c, words in enumerate((occ_w, meas_w)):  # in place: these are fresh gathers
            np.right_shift(words, u0, out=words)
            np.bitwise_and(words, self._bits_mask, out=out[:, c])
        return out

    def _write_vec(self, out: np.ndarray, rows, *, hits: _Hits | None = None) -> None:
        """The vec features of `rows` into `out` (len(rows), F).

        `hits` (all rows, `out` the obs buffer holding the previous step's): the coarse map changed
        only in the blocks of the step's new beam voxels, so only those entries are recomputed.
        """
        # Each feature straight into its float32 columns (the ufuncs compute in float64 and round
        # once on output, as assigning the float64 result would).
        lay = self._lay
        leader = self.leader_vox[rows]
        d = self.home_vox[rows] - leader
        out[:, lay["battery"]] = self.battery_frac[rows]
        onehot = lay["bearing_onehot"]
        out[:, onehot] = 0.0
        out.reshape(-1)[self._vec_row_base[: len(out)] + onehot.start + self.bearing_idx[rows]] = 1.0
        np.multiply(d, self._inv_shape, out=out[:, lay["home_offset"]])
        # Integer squared distance: exact, so the same as summing the float squares.
        np.multiply(np.sqrt(np.einsum("ij,ij->i", d, d)), self._inv_diag, out=out[:, lay["home_dist"].start])
        np.multiply(leader, self._inv_shape_m1, out=out[:, lay["position"]])
        out[:, lay["step_frac"].start] = np.minimum(self.step_idx[rows] * (1.0 / self.config.max_steps), 1.0)
        np.clip(self.battery_frac[rows] - self._rtl[rows], -1.0, 1.0, out=out[:, lay["battery_margin"]])
        np.divide(
            self._meas_count[rows], self._pool_free[self.world_idx[rows]], out=out[:, lay["coverage"].start]
        )
        if not self._nb:
            return
        if hits is not None:
            blk = hits.block
            unm = self._unmeasured.reshape(-1)[hits.row * (self._nb + 1) + blk]
            out.reshape(-1)[self._vec_row_base[hits.row] + lay["coarse_unmeasured"].start + blk] = (
                unm * self._block_inv_vol[blk]
            )
        else:
            np.multiply(
                self._unmeasured[rows, : self._nb], self._block_inv_vol, out=out[:, lay["coarse_unmeasured"]]
            )


class _Hits(NamedTuple):
    """A step's new beam voxels: pair, offset in obs["map"] (bit-word windows), coarse block."""

    row: np.ndarray
    obs_at: np.ndarray | None
    block: np.ndarray | None


def _shifted(a: np.ndarray, off: int) -> np.ndarray:
    """(M, P) bool `a` shifted along axis 1: out[:, q] = a[:, q + off], True where q + off is outside."""
    p = a.shape[1]
    out = np.ones_like(a)
    if off >= 0:
        out[:, : p - off] = a[:, off:]
    else:
        out[:, -off:] = a[:, : p + off]
    return out


def _row_any(flags: np.ndarray) -> np.ndarray:
    """(K, L) bool (or 0/1 uint8) C-contiguous -> (K,) bool: any True per row."""
    dt = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}.get(flags.shape[1])
    if dt is None:
        return flags.any(axis=1)
    return flags.view(dt).reshape(-1) != 0


def _row_counts(flags: np.ndarray) -> np.ndarray:
    """(K, L) bool C-contiguous -> (K,) int64 number of True per row."""
    dt = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}.get(flags.shape[1])
    if dt is None:
        return flags.sum(axis=1)
    # Each byte of a row's word is 0 or 1; the multiply adds them all into the top byte.
    words = flags.view(dt).reshape(-1)
    shift = 8 * (flags.shape[1] - 1)
    return ((words * dt(0x0101010101010101 & np.iinfo(dt).max)) >> dt(shift)).astype(np.int64)


def _row_words(words: np.ndarray, w: int) -> np.ndarray:
    """View of flat column words: item q is the W words q..q+W-1 (one window row) as one void item.

    Gathering whole rows as items copies each with one fixed-size copy, about twice as fast as
    fancy indexing a (W, W) block view (which loops over the block's rows per pair).
    """
    isz = words.itemsize
    view = np.ndarray(
        shape=(words.size - w + 1,), dtype=np.dtype((np.void, w * isz)), buffer=words, strides=(isz,)
    )
    view.setflags(write=False)  # items overlap
    return view


def _spawn_candidates(world: World, max_agl_vox: int, formation: np.ndarray) -> np.ndarray:
    """(K, 4) int64 rows (n, e, u, bearing_idx): leader free near the ground, follower free in the grid."""
    x, y, z = world.shape
    top = world.ground_top_vox()
    nn, ee = np.meshgrid(np.arange(x), np.arange(y), indexing="ij")
    out = []
    for k in range(max_agl_vox + 1):
        u = top + k
        ok = u < z
        for b in range(NUM_BEARINGS):
            fn = nn + formation[b, 0]
            fe = ee + formation[b, 1]
            inside = ok & (fn >= 0) & (fn < x) & (fe >= 0) & (fe < y)
            cn, ce = np.clip(fn, 0, x - 1), np.clip(fe, 0, y - 1)
            cu = np.clip(u, 0, z - 1)
            good = inside & ~world.occupied[cn, ce, cu] & ~world.occupied[nn, ee, cu]
            sel = np.flatnonzero(good.reshape(-1))
            out.append(
                np.stack(
                    [nn.reshape(-1)[sel], ee.reshape(-1)[sel], u.reshape(-1)[sel], np.full(len(sel), b)],
                    axis=1,
                )
            )
    c = np.concatenate(out).astype(np.int64)
    # A fixed order (n, e, u, b) so the same world and draw give the same spawn everywhere.
    order = np.lexsort((c[:, 3], c[:, 2], c[:, 1], c[:, 0]))
    return c[order]
