"""The batched leader-follower scan environment: N pairs in numpy arrays, no Python loop over pairs."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, NUM_ACTIONS, RETURN
from lfscan_cli.env.battery import rtl_cost_frac_from_rates, step_drain_frac
from lfscan_cli.env.config import ENV_VERSION, EnvConfig, config_for_world
from lfscan_cli.env.kernels import motion
from lfscan_cli.env.kernels import row_counts as _row_counts
from lfscan_cli.env.observation import MAP_CHANNELS, vec_layout, vec_size
from lfscan_cli.env.pool import WorldPool, pool_for, world_pool
from lfscan_cli.env.rng import RESET_DRAWS, stream_keys, uniform
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.windows import BitWindows, ByteWindows
from lfscan_cli.errors import EnvError, LfscanError
from lfscan_cli.world.geometry import NUM_BEARINGS
from lfscan_cli.world.grid import World

__all__ = ["EPISODE_STAT_KEYS", "SNAPSHOT_VERSION", "BatchedScanEnv", "env_keys", "world_pool"]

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

SNAPSHOT_VERSION = 1
"""Bumped when the arrays of `BatchedScanEnv.snapshot()` change."""

env_keys = stream_keys  # the name earlier versions exported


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

    Campaigns (`config.campaign_sorties` = S > 1, only with `[gas]`: without a plume they are
    SwarmScanEnv's): when a pair's sortie ends (return, depletion, step limit) and it has flown fewer
    than S, its next sortie begins at once (`_next_sortie`): the same world and plume, the launch voxel
    and bearing, fresh batteries, step 0, the measured map and the gas memory carried, as
    benchmarks/gas_targets.py flies a campaign; after S sorties a fresh world. `sortie` (N,) and the
    episode stats' `sortie` say which sortie it is / was. `[env] r_gas_cell` pays each new
    (downwind, crosswind, height) cell of a campaign in which a beam reads the plume (`_gas_cell_reward`).

    Randomness: only at resets (world draw, spawn), from counter-based per-pair streams: pair i of a
    batch seeded s behaves exactly like a single env seeded s + i (gymnasium's SyncVectorEnv seeding
    convention), which is what makes batched == N single envs testable. `reset(seed=None)` continues
    the streams. Worlds come from `world_pool(config)` (seeded by `config.world_seed`, not by the env
    seed), or the fixed `world` / `worlds` given.

    Buffers: `step` and `reset` return the same preallocated arrays every time (overwritten by the next
    call; copy what you keep, and do not write into them: `step` updates parts of them in place from
    the previous step's contents, `reset` rewrites them whole). `state` is a ScanState of live views
    of the env's arrays. `snapshot()` / `restore()` copy the whole mutable state out and back (exact
    resume of training).

    Layout: the read-only tables of the world pool are one shared `WorldPool` (`env/pool.py`); the
    windows' obstacle and measured channels come from `env/windows.py`; randomness from `env/rng.py`;
    battery rules from `env/battery.py`. Every per-pair array has the pair axis first.

    Version history: v0 (this) - first release.
    """

    version = ENV_VERSION

    # Every array that changes while the env runs (what snapshot() copies): the public state, then
    # the private bookkeeping. Everything else is derived from the config and the pool.
    _STATE_ARRAYS = (
        "leader_vox",
        "follower_vox",
        "bearing_idx",
        "home_vox",
        "battery_frac",
        "step_idx",
        "world_idx",
        "reward",
        "terminated",
        "truncated",
        "final_mask",
        "_leader_flat",
        "_home_cost_frac",
        "_measured_padded",
        "_measured_count",
        "_unmeasured_by_block",
        "_episode_reward",
        "_episode_collisions",
        "_episode_boundary_hits",
        "_episode_gas",
        "beam_ppm_m",
        "_stream_keys",
        "_episode_counter",
        "_follower_at",
        "_window_leader_flat",
    )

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
        if cfg.pairs != 1:
            # Several pairs share a world only in SwarmScanEnv; silently flying one would mislead.
            raise EnvError(
                f"env.pairs = {cfg.pairs}: this env holds one pair per world; several pairs are "
                "lfscan_cli.env.swarm.SwarmScanEnv (lfscan eval --pairs, lfscan fly --pairs)"
            )
        if cfg.campaign_sorties != 1 and cfg.gas is None:
            # Campaign starts (the map carried over) without a plume are SwarmScanEnv's (K = 1 is this
            # env); with [gas] they are this env's (SwarmScanEnv carries no plume).
            raise EnvError(
                f"env.campaign_sorties = {cfg.campaign_sorties}: this env starts every episode on a "
                "fresh map unless it carries [gas]; campaign starts are lfscan_cli.env.swarm.SwarmScanEnv "
                "(pairs = 1 is this env)"
            )
        if not isinstance(num_envs, int | np.integer) or int(num_envs) < 1:
            raise EnvError(f"num_envs must be a positive integer, got {num_envs!r}")
        if world is not None and worlds is not None:
            raise EnvError("give either world or worlds, not both")
        given = [world] if world is not None else (list(worlds) if worlds is not None else None)
        if given is not None:
            if not given or not all(isinstance(w, World) for w in given):
                raise EnvError("worlds must be a non-empty sequence of World")
            shapes = {w.shape for w in given}
            if len(shapes) != 1:
                raise EnvError(f"all worlds must have one shape, got {sorted(shapes)}")
            cfg = config_for_world(cfg, given[0])
            pool = pool_for(cfg, given)
        else:
            try:
                pool = pool_for(cfg)
            except LfscanError as e:
                raise EnvError(f"cannot generate the world pool: {e}") from None
        self.config = cfg
        self.num_envs = int(num_envs)
        self.pool: WorldPool = pool
        self.worlds = list(pool.worlds)
        self._gas = None
        self._state_arrays = self._STATE_ARRAYS
        if cfg.gas is not None:  # [gas]: the plume rides along (lfscan_cli/gas/envplume.py)
            from lfscan_cli.gas.envplume import EnvPlume

            self._gas = EnvPlume(cfg.gas, self.worlds, cfg)
            self._state_arrays = self._STATE_ARRAYS + _GAS_ARRAYS
        self._campaign = cfg.campaign_sorties > 1
        if self._campaign:
            self._state_arrays = self._state_arrays + _CAMPAIGN_ARRAYS
        if cfg.r_gas_cell:
            self._state_arrays = self._state_arrays + ("_gas_cells",)
        self._procedural = cfg.procedural and pool.size > 1
        self._alloc(self.num_envs)
        self._make_spaces()
        self._seed = seed
        self._seeded = False

    # --- construction -----------------------------------------------------------------------------

    def _alloc(self, n: int) -> None:
        cfg, pool = self.config, self.pool
        w = cfg.window_vox
        x, y, z = pool.shape
        h = pool.half_window
        c = len(MAP_CHANNELS)
        f = vec_size(cfg)
        self._occupied = np.zeros((n, x, y, z), dtype=bool)
        self._measured_padded = np.zeros((n, *pool.padded_shape), dtype=bool)
        self._measured = self._measured_padded[:, h : h + x, h : h + y, h : h + z]
        self._measured_flat = self._measured_padded.reshape(-1)
        self._battery_start = np.asarray(cfg.battery_start_frac, dtype=np.float32)
        self._env_base = np.arange(n, dtype=np.int64) * pool.padded_size
        self._rows = np.arange(n, dtype=np.int64)
        self.leader_vox = np.zeros((n, 3), dtype=np.int64)
        self.follower_vox = np.zeros((n, 3), dtype=np.int64)
        self.bearing_idx = np.zeros((n,), dtype=np.int64)
        self.home_vox = np.zeros((n, 3), dtype=np.int64)
        self.battery_frac = np.ones((n, 2), dtype=np.float32)
        self.step_idx = np.zeros((n,), dtype=np.int64)
        self.world_idx = np.zeros((n,), dtype=np.int64)
        self._leader_flat = np.zeros((n,), dtype=np.int64)
        """The leader's padded flat offset within its pair's grid."""
        self._home_cost_frac = np.zeros((n, 2), dtype=np.float64)
        """Battery the trip home costs from where the pair is (also what a RETURN drains)."""
        self._measured_count = np.zeros((n,), dtype=np.int64)
        self._unmeasured_by_block = np.zeros((n, max(pool.block_count, 1) + 1), dtype=np.float64)
        self._episode_reward = np.zeros((n,), dtype=np.float64)
        self._episode_collisions = np.zeros((n,), dtype=np.int64)
        self._episode_boundary_hits = np.zeros((n,), dtype=np.int64)
        self.beam_ppm_m = np.full((n,), np.nan)
        """[gas] only: each pair's beam reading this step (background included), ppm*m; NaN: no clear beam."""
        self._episode_gas = np.zeros((n,), dtype=np.float64)
        if self._gas is not None:
            from lfscan_cli.gas.envplume import SRC_FIELDS, WIND_FIELDS

            bn, be = self._gas.blocks
            self._gas_sources = np.zeros((n, self._gas.num_sources, SRC_FIELDS))
            """[gas]: each pair's sources this episode (north, east, ground up, height, rate, speed)."""
            self._gas_wind = np.zeros((n, WIND_FIELDS))
            """[gas]: each pair's wind this episode (downwind unit, speed, Briggs coefficients, class)."""
            self._gas_last = np.zeros((n,))
            """[gas]: the last beam's excess, ppm*m (0 when it was blocked)."""
            self._gas_max = np.zeros((n,))
            self._gas_block_max = np.zeros((n, bn * be))
            """[gas]: per horizontal block the largest beam excess with the leader in it, ppm*m."""
            if cfg.r_gas_cell:
                x, y, z = pool.shape
                self._cell_half = float(np.ceil(0.5 * np.hypot(x, y)))
                self._cell_dims = (
                    int(np.ceil(2 * self._cell_half / cfg.gas_cell_downwind_vox)),
                    int(np.ceil(2 * self._cell_half / cfg.gas_cell_crosswind_vox)),
                    cfg.gas_cell_heights_vox,
                )
                self._gas_cells = np.zeros((n, int(np.prod(self._cell_dims))), dtype=bool)
                """[gas] r_gas_cell: the campaign's cells (downwind, crosswind, height) a beam found gas in."""
        self.sortie = np.ones((n,), dtype=np.int64)
        """(N,) each pair's sortie of its campaign, from 1 (`config.campaign_sorties`; always 1 without)."""
        self._home_bearing = np.zeros((n,), dtype=np.int64)
        """The bearing each pair launched with (a campaign's later sorties launch with it again)."""
        self._stream_keys = np.zeros((n,), dtype=np.uint64)
        self._episode_counter = np.zeros((n,), dtype=np.uint64)
        self.obs: dict[str, np.ndarray] = {
            "map": np.zeros((n, c, w, w, w), dtype=np.uint8),
            "vec": np.zeros((n, f), dtype=np.float32),
        }
        self._map3 = self.obs["map"].reshape(n, c, w * w * w)
        self._map_flat = self.obs["map"].reshape(-1)
        self._map_base = np.arange(n, dtype=np.int64) * (c * w**3)
        # Flat offset in obs["map"] of each pair's follower channel.
        self._follower_base = self._map_base + 2 * w**3
        # Where in obs["map"] the follower voxel of each pair was last set (step clears just that).
        self._follower_at = self._follower_base.copy()
        # Window corner (leader's padded flat offset) each pair's obs windows were last built for.
        self._window_leader_flat = np.full((n,), -1, dtype=np.int64)
        self._vec_row_base = np.arange(n, dtype=np.int64) * f
        self._bit_windows = BitWindows(pool, w, self.obs["map"]) if pool.column_bits is not None else None
        self._byte_windows = (
            ByteWindows(pool, w, self._measured_flat, n) if self._bit_windows is None else None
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
            occupied=self._occupied,
            measured=self._measured,
            leader_vox=self.leader_vox,
            follower_vox=self.follower_vox,
            bearing_idx=self.bearing_idx,
            home_vox=self.home_vox,
            battery_frac=self.battery_frac,
            step_idx=self.step_idx,
            spacing_vox=cfg.spacing_vox,
        )
        self._layout = vec_layout(cfg)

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
        return self.pool.free_count[self.world_idx]

    @property
    def measured_count(self) -> np.ndarray:
        """(N,) voxels measured so far this episode."""
        return self._measured_count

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
            self._stream_keys[:] = stream_keys(int(s), self.num_envs)
            self._episode_counter[:] = 0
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
        cfg, pool = self.config, self.pool
        st = pool.step
        code = pool.voxel_code
        world_base = self.world_idx * pool.padded_size
        leader_flat = self._leader_flat
        bearing = self.bearing_idx

        leader_next, boundary, collision, move_ok, orbit_ok = motion(
            st, code, world_base, leader_flat, bearing, a
        )

        is_ret = a == RETURN
        # Energy: hover every step (not on return), moves and orbits that happen, the trip home on return.
        drain = step_drain_frac(pool.tables, a, move_ok | orbit_ok, bearing, self._home_cost_frac)

        # Apply the motion.
        self.leader_vox += st.move_delta[a * 2 + move_ok]
        np.copyto(self.leader_vox, self.home_vox, where=is_ret[:, None])
        np.copyto(leader_flat, leader_next, where=move_ok)
        if is_ret.any():
            leader_flat[is_ret] = (self.home_vox[is_ret] + pool.half_window) @ pool.strides
        bearing += ACTION_BEARING_STEP[a] * orbit_ok
        bearing %= NUM_BEARINGS
        np.add(self.leader_vox, pool.tables.formation[bearing], out=self.follower_vox)
        self.battery_frac -= drain.astype(np.float32)

        # Beam measurement from the new positions (not on return: the pair is flying home).
        new_vox, hits = self._measure(self._rows, world_base, skip=is_ret)
        if self._gas is not None:
            gas_max_before = self._gas_max.copy()
            gas_ppm_m = self._gas_step(world_base, is_ret)
        else:
            gas_ppm_m = 0.0

        # Batteries: depleted when below the cost home (plus the reserve); on return, when below zero.
        self._home_cost_frac[:] = rtl_cost_frac_from_rates(self.leader_vox, self.home_vox, pool.tables.rates)
        need = self._home_cost_frac + cfg.battery_reserve_frac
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
        if self._gas is not None:
            rew = rew + cfg.gas.r_gas_per_ppm_m * gas_ppm_m
            if cfg.gas.r_gas_log:  # pays only beams that measured new voxels (no reward for circling)
                from lfscan_cli.gas.envplume import EXCESS_SCALE_PPM_M

                rew = rew + cfg.gas.r_gas_log * np.log1p(gas_ppm_m / EXCESS_SCALE_PPM_M) * (new_vox > 0)
            if cfg.gas.r_gas_found or cfg.gas.r_gas_high:
                rew = rew + self._gas_search_reward(gas_max_before)
            if cfg.r_gas_cell:
                rew = rew + self._gas_cell_reward(gas_ppm_m)
        self.reward[:] = rew
        self.step_idx += 1
        np.logical_or(is_ret, depleted, out=self.terminated)
        np.logical_and(~self.terminated, self.step_idx >= cfg.max_steps, out=self.truncated)
        self._episode_reward += rew
        self._episode_collisions += collision
        self._episode_boundary_hits += boundary

        done = self.terminated | self.truncated
        self._write_obs(None, hits=hits)
        self.final_mask[:] = done
        if done.any():
            rows = np.flatnonzero(done)
            self._record(rows, depleted[rows], (is_ret & ~depleted)[rows])
            self.final_obs["map"][rows] = self.obs["map"][rows]
            self.final_obs["vec"][rows] = self.obs["vec"][rows]
            if self._campaign:
                more = self.sortie[rows] < cfg.campaign_sorties
                self._next_sortie(rows[more])
                self._reset_rows(rows[~more])
            else:
                self._reset_rows(rows)
            self._write_obs(rows)
        return self.obs, self.reward, self.terminated, self.truncated

    def pop_episode_stats(self) -> dict[str, np.ndarray]:
        """Metrics of the episodes finished since the last call (arrays keyed by EPISODE_STAT_KEYS, and
        with [gas] also `gas_excess_ppm_m`, the episode's summed beam excess over background, ppm*m).

        coverage = measured free voxels / free voxels of the world; batteries are what was left;
        returned_home = ended by return to launch without depletion. Order: by finishing step, then env.
        """
        keys = EPISODE_STAT_KEYS + (("gas_excess_ppm_m",) if self._gas is not None else ())
        keys += ("sortie",) if self._campaign else ()
        if not self._stats:
            dtypes = {**_STAT_DTYPES, "gas_excess_ppm_m": np.float64, "sortie": np.int64}
            out: dict[str, np.ndarray] = {k: np.zeros((0,), dtype=dtypes[k]) for k in keys}
        else:
            out = {k: np.concatenate([s[k] for s in self._stats]) for k in keys}
        self._stats.clear()
        return out

    def action_masks(self) -> np.ndarray:
        """(N, 9) bool valid-action mask for the current state (see `valid_action_mask`)."""
        pool = self.pool
        occ = pool.occupied_flat
        world_base = self.world_idx * pool.padded_size
        leader_flat = self._leader_flat
        mask = np.ones((self.num_envs, NUM_ACTIONS), dtype=bool)
        follower_flat = leader_flat + pool.step.formation_flat[self.bearing_idx]
        for a in range(6):
            d = pool.step.delta_flat[a]
            mask[:, a] = (occ[world_base + leader_flat + d] == 0) & (occ[world_base + follower_flat + d] == 0)
        for j in range(2):
            arc = pool.step.arc_flat[self.bearing_idx, j] + leader_flat[:, None]
            mask[:, 6 + j] = ~occ[world_base[:, None] + arc].any(axis=1)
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
        pool = self.pool
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        lv = np.asarray(leader_vox, dtype=np.int64).reshape(len(rows), 3)
        b = np.asarray(bearing_idx, dtype=np.int64).reshape(len(rows)) % NUM_BEARINGS
        fv = lv + pool.tables.formation[b]
        for name, v in (("leader", lv), ("follower", fv)):
            inside = np.all((v >= 0) & (v < np.asarray(pool.shape)), axis=1)
            c = np.clip(v, 0, np.asarray(pool.shape) - 1)
            if not (inside & ~self._occupied[rows, c[:, 0], c[:, 1], c[:, 2]]).all():
                raise EnvError(f"cannot place: a {name} voxel is outside the grid or occupied")
        self.leader_vox[rows] = lv
        self.bearing_idx[rows] = b
        self.follower_vox[rows] = fv
        self._leader_flat[rows] = (lv + pool.half_window) @ pool.strides
        if home_vox is not None:
            self.home_vox[rows] = np.asarray(home_vox, dtype=np.int64).reshape(len(rows), 3)
        if battery_frac is not None:
            self.battery_frac[rows] = np.asarray(battery_frac, dtype=np.float32).reshape(len(rows), 2)
        self._home_cost_frac[rows] = rtl_cost_frac_from_rates(
            self.leader_vox[rows], self.home_vox[rows], pool.tables.rates
        )
        self._measure(rows, self.world_idx[rows] * pool.padded_size)
        self._write_obs(rows)
        return self.obs

    def next_sortie(self, rows) -> dict[str, np.ndarray]:
        """Begin pairs `rows`' next campaign sortie now, exactly as `config.campaign_sorties` begins it
        after a return (`_next_sortie`: back at the launch voxel and bearing, fresh batteries, step 0,
        the map and gas memory kept, the last beam's excess 0); returns the updated obs buffers. For a
        caller that ends sorties itself (benchmarks/gas_targets.py's sequential campaign)."""
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        self._next_sortie(rows)
        self._write_obs(rows)
        return self.obs

    def snapshot(self) -> dict[str, Any]:
        """Copies of everything that changes while the env runs: arrays by name, plus "obs.map",
        "obs.vec" and the scalar "seeded". `restore(snapshot)` puts them back exactly. Not in it:
        the queue of finished episodes' stats (pop them first, as training does before a checkpoint)."""
        out: dict[str, Any] = {name: getattr(self, name).copy() for name in self._state_arrays}
        if self._bit_windows is not None:
            out["_measured_words"] = self._bit_windows.measured_words.copy()
        out["obs.map"] = self.obs["map"].copy()
        out["obs.vec"] = self.obs["vec"].copy()
        out["seeded"] = bool(self._seeded)
        return out

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Put a `snapshot()` back in place (views such as `state` and `obs` stay the same arrays).

        Raises EnvError naming the first array that is missing or has another shape or dtype (a
        snapshot of an env with another config or batch size).
        """
        want = dict.fromkeys(self._state_arrays)
        if self._bit_windows is not None:
            want["_measured_words"] = None
        targets = {name: getattr(self, name) for name in self._state_arrays}
        if self._bit_windows is not None:
            targets["_measured_words"] = self._bit_windows.measured_words
        targets["obs.map"] = self.obs["map"]
        targets["obs.vec"] = self.obs["vec"]
        for name, target in targets.items():
            saved = snapshot.get(name)
            if not isinstance(saved, np.ndarray):
                raise EnvError(f"the env snapshot lacks {name}")
            if saved.shape != target.shape or saved.dtype != target.dtype:
                raise EnvError(
                    f"the env snapshot's {name} is {saved.dtype} {saved.shape}, this env needs "
                    f"{target.dtype} {target.shape}"
                )
        world_idx = snapshot["world_idx"]
        if world_idx.size and (world_idx.min() < 0 or world_idx.max() >= self.pool.size):
            raise EnvError("the env snapshot's world_idx is outside this env's world pool")
        for name, target in targets.items():
            target[...] = snapshot[name]
        self._occupied[...] = self.pool.occupied[self.world_idx]
        self._seeded = bool(snapshot.get("seeded", True))
        self._stats.clear()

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
        self, rows: np.ndarray, world_base: np.ndarray, skip: np.ndarray | None = None
    ) -> tuple[np.ndarray, _Hits | None]:
        """Mark the beam voxels of `rows` measured where the line is clear.

        Returns the new voxels per row and, when `rows` is every pair (a step), where the new voxels
        are (for `_write_obs(hits=...)`; None otherwise).
        """
        pool, st = self.pool, self.pool.step
        b = self.bearing_idx[rows]
        leader_flat = self._leader_flat[rows]
        clear = (pool.beam_clear[world_base + leader_flat] >> b.astype(np.uint8)) & np.uint8(1)
        if skip is not None:
            clear[skip] = 0
        line = st.line_flat[b] + leader_flat[:, None]
        cells = self._env_base[rows, None] + line
        new = np.greater(st.line_valid[b], self._measured_flat[cells])  # valid and not yet measured
        new &= clear.view(bool)[:, None]
        fi = np.flatnonzero(new)
        hit = cells.reshape(-1)[fi]
        self._measured_flat[hit] = True
        if self._bit_windows is not None:
            self._bit_windows.mark(hit)
        count = _row_counts(new)
        self._measured_count[rows] += count
        line_len = new.shape[1]
        hits = None
        if rows is self._rows:
            hit_row = fi // line_len
            obs_at = (
                st.line_obs[b].reshape(-1)[fi] + self._map_base[hit_row]
                if self._bit_windows is not None
                else None
            )
            hits = _Hits(hit_row, obs_at, None)
        nb = pool.block_count
        if nb:
            blk = pool.block_of_voxel[line.reshape(-1)[fi]]
            if hits is not None:
                hits = hits._replace(block=blk)
                # Every pair once: subtract each new voxel from its block in place.
                np.subtract.at(self._unmeasured_by_block.reshape(-1), hit_row * (nb + 1) + blk, 1.0)
            else:  # `rows` may repeat (place): one update per listed row, as a fancy assignment does
                ids = (fi // line_len) * (nb + 1) + blk
                k = len(rows)
                self._unmeasured_by_block[rows] -= np.bincount(ids, minlength=k * (nb + 1)).reshape(k, nb + 1)
        return count, hits

    def _gas_step(self, world_base: np.ndarray, skip: np.ndarray) -> np.ndarray:
        """[gas]: each pair's beam this step (`beam_ppm_m`); returns the excess over background, ppm*m."""
        assert self._gas is not None
        pool = self.pool
        clear = (
            pool.beam_clear[world_base + self._leader_flat] >> self.bearing_idx.astype(np.uint8)
        ) & np.uint8(1)
        rows = np.flatnonzero(clear.view(bool) & ~skip)
        excess = np.zeros(self.num_envs)
        self.beam_ppm_m[:] = np.nan
        if rows.size:
            lv, fv = self.leader_vox[rows], self.follower_vox[rows]
            excess[rows] = self._gas.excess_ppm_m(self._gas_sources[rows], self._gas_wind[rows], lv, fv)
            length_m = np.linalg.norm((fv - lv).astype(np.float64), axis=1) * self._gas.voxel_m
            self.beam_ppm_m[rows] = self.config.gas.background_ppm * length_m + excess[rows]
            blk = self._gas.block_of(lv)
            self._gas_block_max[rows, blk] = np.maximum(self._gas_block_max[rows, blk], excess[rows])
        self._episode_gas += excess
        self._gas_last[:] = excess
        np.maximum(self._gas_max, excess, out=self._gas_max)
        return excess

    def _gas_search_reward(self, gas_max_before: np.ndarray) -> np.ndarray:
        """[gas] r_gas_found, r_gas_high: the bonus for the episode's first beam reaching FOUND_PPM_M, and
        the penalty for the leader's height above the ground (/ grid height) while no beam had."""
        from lfscan_cli.gas.envplume import FOUND_PPM_M

        g = self.config.gas
        searching = gas_max_before < FOUND_PPM_M
        out = g.r_gas_found * (searching & (self._gas_max >= FOUND_PPM_M))
        if g.r_gas_high:
            agl = self._gas.frame(self.world_idx, self.leader_vox, self._gas_wind)[:, 2]
            out = out - g.r_gas_high * agl * searching
        return out

    def _gas_cell_reward(self, excess: np.ndarray) -> np.ndarray:
        """[env] r_gas_cell: for each pair whose beam this step reads >= FOUND_PPM_M with the leader in a
        cell (downwind, crosswind bins of the wind's frame from the grid's centre; height above the
        column's ground below gas_cell_heights_vox) no beam of its campaign found gas in before, the
        bonus times the beam's crosswind share (|sin| of the angle between beam and wind, horizontal)."""
        from lfscan_cli.gas.envplume import FOUND_PPM_M

        cfg = self.config
        out = np.zeros(self.num_envs)
        rows = np.flatnonzero(excess >= FOUND_PPM_M)
        if not rows.size:
            return out
        lv = self.leader_vox[rows]
        w = self._gas_wind[rows, 0:2]
        x, y, _ = self.pool.shape
        dn = lv[:, 0] + 0.5 - 0.5 * x
        de = lv[:, 1] + 0.5 - 0.5 * y
        nd, nc, nh = self._cell_dims
        half = self._cell_half
        di = np.clip(((dn * w[:, 0] + de * w[:, 1] + half) // cfg.gas_cell_downwind_vox), 0, nd - 1)
        ci = np.clip(((-dn * w[:, 1] + de * w[:, 0] + half) // cfg.gas_cell_crosswind_vox), 0, nc - 1)
        hi = lv[:, 2] - self._gas.ground_top[self.world_idx[rows], lv[:, 0], lv[:, 1]]
        idx = ((di.astype(np.int64) * nc + ci.astype(np.int64)) * nh + hi).astype(np.int64)
        new = (hi >= 0) & (hi < nh)
        new[new] = ~self._gas_cells[rows[new], idx[new]]
        if not new.any():
            return out
        r, k = rows[new], idx[new]
        self._gas_cells[r, k] = True
        b = (self.follower_vox[r] - self.leader_vox[r])[:, 0:2].astype(np.float64)
        ww = w[new]
        norm = np.hypot(b[:, 0], b[:, 1])
        share = np.abs(b[:, 0] * ww[:, 1] - b[:, 1] * ww[:, 0]) / np.maximum(norm, 1e-12)
        out[r] = cfg.r_gas_cell * share
        return out

    def gas_episode_config(self, row: int):
        """[gas]: the GasConfig of pair `row`'s steady plume this episode (with the env's turbulence and
        sensor settings)."""
        if self._gas is None:
            raise EnvError("this env has no [gas] plume")
        return self._gas.episode_config(self._gas_sources[row], self._gas_wind[row])

    def _reset_rows(self, rows: np.ndarray) -> None:
        pool = self.pool
        keys = self._stream_keys[rows]
        ep = self._episode_counter[rows]
        if self._procedural:
            u = uniform(keys, ep, RESET_DRAWS)
            widx = np.minimum((u[:, 0] * pool.size).astype(np.int64), pool.size - 1)
            u_spawn = u[:, 1]
        else:
            widx = np.zeros(len(rows), dtype=np.int64)
            u_spawn = uniform(keys, ep, 1)
        cnt = pool.spawn_count[widx]
        pick = pool.spawn_start[widx] + np.minimum((u_spawn * cnt).astype(np.int64), cnt - 1)
        self._episode_counter[rows] += np.uint64(1)
        c = pool.spawn[pick]
        self.world_idx[rows] = widx
        self.leader_vox[rows] = c[:, 0:3]
        self.home_vox[rows] = c[:, 0:3]
        self.bearing_idx[rows] = c[:, 3]
        self.follower_vox[rows] = c[:, 4:7]
        self._leader_flat[rows] = c[:, 7]
        self.battery_frac[rows] = self._battery_start
        self.step_idx[rows] = 0
        self._home_cost_frac[rows] = 0.0
        self.sortie[rows] = 1
        self._home_bearing[rows] = c[:, 3]
        self._occupied[rows] = pool.occupied[widx]
        self._measured_padded[rows] = False
        if self._bit_windows is not None:
            self._bit_windows.clear(rows)
        self._measured_count[rows] = 0
        nb = pool.block_count
        if nb:
            self._unmeasured_by_block[rows, :nb] = pool.block_free[widx]
            self._unmeasured_by_block[rows, nb] = 0.0
        self._episode_reward[rows] = 0.0
        self._episode_gas[rows] = 0.0
        if self._gas is not None:
            from lfscan_cli.gas.envplume import GAS_DRAW_BASE

            u_gas = uniform(keys, ep, np.arange(GAS_DRAW_BASE, GAS_DRAW_BASE + 7, dtype=np.uint64))
            self._gas.fill(rows, widx, u_gas, self._gas_sources, self._gas_wind)
            self._gas_last[rows] = 0.0
            self._gas_max[rows] = 0.0
            self._gas_block_max[rows] = 0.0
            if self.config.r_gas_cell:
                self._gas_cells[rows] = False
        self._episode_collisions[rows] = 0
        self._episode_boundary_hits[rows] = 0
        # The beam is on from the start: the spawn line counts for coverage (no reward).
        self._measure(rows, widx * pool.padded_size)

    def _next_sortie(self, rows: np.ndarray) -> None:
        """Campaign (`config.campaign_sorties` > 1): pairs `rows` begin their next sortie at once, as an
        operator flies it (`benchmarks/gas_targets.py`'s sequential campaign; SwarmScanEnv's campaign
        starts): the same world and plume, the pair back at its launch voxel and bearing, fresh batteries,
        step 0, the measured map, coverage and coarse map kept, and with [gas] the gas memory (largest
        excess, per-block largest excess, r_gas_cell's cells) kept; the last beam's excess is 0 (the
        pair flew home without reading; a flight continued with `--continue` starts so too). The beam
        measures from the launch (no reward). No random draw is spent."""
        if not len(rows):
            return
        pool = self.pool
        self.sortie[rows] += 1
        home = self.home_vox[rows]
        b = self._home_bearing[rows]
        self.leader_vox[rows] = home
        self.bearing_idx[rows] = b
        self.follower_vox[rows] = home + pool.tables.formation[b]
        self._leader_flat[rows] = (home + pool.half_window) @ pool.strides
        self.battery_frac[rows] = self._battery_start
        self.step_idx[rows] = 0
        self._home_cost_frac[rows] = 0.0
        self._episode_reward[rows] = 0.0
        self._episode_gas[rows] = 0.0
        self._episode_collisions[rows] = 0
        self._episode_boundary_hits[rows] = 0
        if self._gas is not None:
            self._gas_last[rows] = 0.0
        self._measure(rows, self.world_idx[rows] * pool.padded_size)

    def _record(self, rows: np.ndarray, depleted: np.ndarray, returned: np.ndarray) -> None:
        self._stats.append(
            {
                "env_idx": rows.copy(),
                "world_idx": self.world_idx[rows].copy(),
                "coverage": self._measured_count[rows] / self.pool.free_count[self.world_idx[rows]],
                "reward": self._episode_reward[rows].copy(),
                "steps": self.step_idx[rows].copy(),
                "collisions": self._episode_collisions[rows].copy(),
                "boundary_hits": self._episode_boundary_hits[rows].copy(),
                "battery_leader": self.battery_frac[rows, 0].astype(np.float64),
                "battery_follower": self.battery_frac[rows, 1].astype(np.float64),
                "depleted": depleted.copy(),
                "returned_home": returned.copy(),
                "truncated": self.truncated[rows].copy(),
                "measured_vox": self._measured_count[rows].copy(),
            }
        )
        if self._gas is not None:  # [gas]: the episode's summed beam excess over background
            self._stats[-1]["gas_excess_ppm_m"] = self._episode_gas[rows].copy()
        if self._campaign:  # the campaign sortie each ended episode was (1 = a fresh map)
            self._stats[-1]["sortie"] = self.sortie[rows].copy()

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
        corner = self.pool.window_corner
        follower_obs = self.pool.step.follower_obs
        bits = self._bit_windows
        if rows is None:
            if hits is not None:
                self._map_flat[self._follower_at] = 0
            else:
                self._map3[:, 2] = 0
            if bits is not None:
                if hits is not None:
                    moved = np.flatnonzero(self._leader_flat != self._window_leader_flat)
                    self._build_windows(None if len(moved) == n else moved)
                    self._map_flat[hits.obs_at] = 1  # rebuilt windows have them already
                else:
                    self._build_windows(None)
            else:
                occ, meas = self._byte_windows.windows(self._rows, self._leader_flat - corner, self.world_idx)
                self._map3[:, 0] = occ.reshape(n, -1)
                self._map3[:, 1] = meas.reshape(n, -1)
            # After the windows: the last window row's 16-byte item zeroed the channel's first bytes.
            np.add(self._follower_base, follower_obs[self.bearing_idx], out=self._follower_at)
            self._map_flat[self._follower_at] = 1
            self._write_vec(vec, slice(None), hits=hits)
            return
        k = len(rows)
        start = self._leader_flat[rows] - corner
        if bits is not None:
            self._map3[rows, :2] = bits.windows(rows, start, self.world_idx[rows])
            self._window_leader_flat[rows] = self._leader_flat[rows]
        else:
            occ, meas = self._byte_windows.windows(rows, start, self.world_idx[rows])
            self._map3[rows, 0] = occ.reshape(k, -1)
            self._map3[rows, 1] = meas.reshape(k, -1)
        self._map3[rows, 2] = 0
        at = self._follower_base[rows] + follower_obs[self.bearing_idx[rows]]
        self._follower_at[rows] = at
        self._map_flat[at] = 1
        tmp = np.empty((k, vec.shape[1]), dtype=np.float32)
        self._write_vec(tmp, rows)
        vec[rows] = tmp

    def _build_windows(self, rows: np.ndarray | None) -> None:
        """Write the obstacle and measured channels of `rows` (None = all pairs) into obs["map"]."""
        all_rows = rows is None
        if all_rows:
            rows = self._rows
        start = self._leader_flat[rows] - self.pool.window_corner
        self._bit_windows.build(rows, start, self.world_idx[rows], all_rows=all_rows)
        self._window_leader_flat[rows] = self._leader_flat[rows]

    def _write_vec(self, out: np.ndarray, rows, *, hits: _Hits | None = None) -> None:
        """The vec features of `rows` into `out` (len(rows), F).

        `hits` (all rows, `out` the obs buffer holding the previous step's): the coarse map changed
        only in the blocks of the step's new beam voxels, so only those entries are recomputed.
        """
        # Each feature straight into its float32 columns (the ufuncs compute in float64 and round
        # once on output, as assigning the float64 result would).
        lay = self._layout
        pool, st = self.pool, self.pool.step
        leader = self.leader_vox[rows]
        d = self.home_vox[rows] - leader
        out[:, lay["battery"]] = self.battery_frac[rows]
        onehot = lay["bearing_onehot"]
        out[:, onehot] = 0.0
        out.reshape(-1)[self._vec_row_base[: len(out)] + onehot.start + self.bearing_idx[rows]] = 1.0
        np.multiply(d, st.inv_shape, out=out[:, lay["home_offset"]])
        # Integer squared distance: exact, so the same as summing the float squares.
        np.multiply(np.sqrt(np.einsum("ij,ij->i", d, d)), st.inv_diag, out=out[:, lay["home_dist"].start])
        np.multiply(leader, st.inv_shape_m1, out=out[:, lay["position"]])
        out[:, lay["step_frac"].start] = np.minimum(self.step_idx[rows] * (1.0 / self.config.max_steps), 1.0)
        np.clip(
            self.battery_frac[rows] - self._home_cost_frac[rows], -1.0, 1.0, out=out[:, lay["battery_margin"]]
        )
        np.divide(
            self._measured_count[rows],
            pool.free_count[self.world_idx[rows]],
            out=out[:, lay["coverage"].start],
        )
        if self._gas is not None and self.config.gas.observe:
            self._write_gas_vec(out, rows)
        nb = pool.block_count
        if not nb:
            return
        if hits is not None:
            blk = hits.block
            unm = self._unmeasured_by_block.reshape(-1)[hits.row * (nb + 1) + blk]
            out.reshape(-1)[self._vec_row_base[hits.row] + lay["coarse_unmeasured"].start + blk] = (
                unm * pool.block_inv_volume[blk]
            )
        else:
            np.multiply(
                self._unmeasured_by_block[rows, :nb],
                pool.block_inv_volume,
                out=out[:, lay["coarse_unmeasured"]],
            )

    def _write_gas_vec(self, out: np.ndarray, rows) -> None:
        """[gas] observe: the gas features of `rows` (gas/envplume.py) into `out`."""
        from lfscan_cli.gas.live import write_gas_features  # the one definition, shared with flights

        wind = self._gas_wind[rows]
        frame = None
        if self.config.gas.observe_frame:
            frame = self._gas.frame(self.world_idx[rows], self.leader_vox[rows], wind)
        write_gas_features(
            out[:, self._layout["gas"]],
            wind[:, 0:2],
            wind[:, 2],
            self._gas_last[rows],
            self._gas_max[rows],
            self._gas_block_max[rows],
            frame,
        )


_GAS_ARRAYS = ("_gas_sources", "_gas_wind", "_gas_last", "_gas_max", "_gas_block_max")
"""[gas] only: the per-pair plume and the gas observation's memory (in snapshots of such envs)."""
_CAMPAIGN_ARRAYS = ("sortie", "_home_bearing")
"""campaign_sorties > 1 only: each pair's sortie and launch bearing (in snapshots of such envs)."""


class _Hits(NamedTuple):
    """A step's new beam voxels: pair, offset in obs["map"] (bit-word windows), coarse block."""

    row: np.ndarray
    obs_at: np.ndarray | None
    block: np.ndarray | None
