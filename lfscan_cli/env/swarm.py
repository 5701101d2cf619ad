"""Several leader-follower pairs per world: N worlds x K pairs in numpy arrays, no Python loop over pairs.

The pair axis of DESIGN.md ("arrays gain a pair axis after the world axis"): row r = world r // K, pair
r % K. A pair is one agent with its own observation; the measured map belongs to the world. With
K = 1 this env is the single-pair BatchedScanEnv step for step (same streams, same spawns, same
rewards; the observation has one more channel, always empty for K = 1): `tests/env/test_swarm.py`
checks that, and checks K > 1 against the slow reference `env/swarm_reference.py`.

Two step kernels, bit for bit the same (`tests/env/test_swarm_kernels.py`), chosen by `kernel=`:
- "numpy": BatchedScanEnv's kernel (the read-only tables of the shared `WorldPool`, `env/pool.py`;
  the bit-word window builder of `env/windows.py` with one measured map per world, `map_rows`; the
  motion rule of `env/kernels.py`; the battery rules of `env/battery.py`), as array operations.
- "numba" (the default when numba is installed): the same step compiled, one pass over the rows
  (`env/swarm_kernels.py`); about twice the pair-steps/s of the K single-pair envs stepped in turn
  (`benchmarks/env_throughput.py --pairs 4`).
Both write per step only what changed: the windows of the pairs whose leader moved (numba: shifted
by the one voxel and the new face copied in; a jump rebuilds), the step's new beam voxels of the
world in every other window they fall in, the follower and other-pairs voxels (2 (K - 1) other UAVs
per pair) cleared where they were and set where they are; the separation test runs only on pairs
of a world whose leaders are near enough to meet. Idle pairs are not written at all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX, NUM_ACTIONS, RETURN
from lfscan_cli.env.battery import rtl_cost_frac_from_rates, step_drain_frac
from lfscan_cli.env.config import EnvConfig, config_for_world
from lfscan_cli.env.kernels import motion
from lfscan_cli.env.kernels import row_counts as _row_counts
from lfscan_cli.env.observation import vec_layout, vec_size
from lfscan_cli.env.pool import WorldPool, pool_for
from lfscan_cli.env.rng import stream_keys, uniform
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.windows import BitWindows, ByteWindows
from lfscan_cli.errors import EnvError, LfscanError
from lfscan_cli.world.geometry import NUM_BEARINGS
from lfscan_cli.world.grid import World

SWARM_CHANNELS = ("obstacle", "measured", "follower", "other_pairs")
"""Map channels of a pair's window: the single-pair ones, then the UAVs of the other pairs."""

_STAT_DTYPES = {
    "env_idx": np.int64,
    "world_row": np.int64,
    "pair_idx": np.int64,
    "world_idx": np.int64,
    "sortie": np.int64,
    "coverage": np.float64,
    "reward": np.float64,
    "steps": np.int64,
    "collisions": np.int64,
    "boundary_hits": np.int64,
    "separation_blocks": np.int64,
    "battery_leader": np.float64,
    "battery_follower": np.float64,
    "depleted": np.bool_,
    "returned_home": np.bool_,
    "truncated": np.bool_,
    "measured_vox": np.int64,
}
SWARM_STAT_KEYS = tuple(_STAT_DTYPES)
KERNELS = ("auto", "numba", "numpy")
"""Step kernels of SwarmScanEnv (`kernel=`): "numba" (compiled, `env/swarm_kernels.py`, needs numba),
"numpy" (array operations only), "auto" = numba when it is installed."""
_SPARE = 64
"""Bytes after the observation map in its buffer: where "no voxel" offsets of the other-pairs
channel point (so setting and clearing them needs no mask)."""


def strip_bounds(size_n_vox: int, pairs: int, pair_idx: int, separation_vox: int) -> tuple[int, int]:
    """North range [lo, hi) where pair `pair_idx` of `pairs` launches (both UAVs) and the lawnmower sweeps.

    The grid's north axis is cut into `pairs` strips; between two strips each side keeps
    ceil((separation - 1) / 2) voxels free, so two launch points of different pairs are always at
    least the separation apart. One pair: the whole grid.
    """
    lo = pair_idx * size_n_vox // pairs
    hi = (pair_idx + 1) * size_n_vox // pairs
    m = (separation_vox) // 2
    if pair_idx > 0:
        lo += m
    if pair_idx < pairs - 1:
        hi -= m
    return lo, hi


class SwarmScanEnv:
    """K leader-follower pairs in each of N worlds, all stepped together.

    Rows: R = N * K, row r is pair r % K of world r // K; actions, rewards, terminated, truncated
    and observations have the leading axis R. Each pair: its own launch column (pair p launches in
    the north strip `strip_bounds(X, K, p, separation)`), batteries, formation and orbit, the nine
    actions of BatchedScanEnv with its costs and rewards. Shared per world: the measured map, the
    coverage and the coarse map of unmeasured volume in `vec`.

    Observation: `map` (R, 4, W, W, W) uint8 with the channels obstacle, measured (the world's
    shared map), follower and other pairs (the leaders and followers of the world's other pairs
    still flying); `vec` (R, F) as BatchedScanEnv's (coverage and coarse map are the world's).

    Several pairs:
    - A move or orbit is blocked (both UAVs of the pair stay, r_separation is charged, a
      `separation_block` is counted) when one of the pair's UAVs would end closer than
      `separation_vox` (Euclidean, voxel indices) to a UAV of another pair still flying: its
      position now or where it is moving this step (conservative, so simultaneous moves never meet).
      Beams are not blocked by other pairs' UAVs.
    - A new voxel measured by two pairs in the same step counts once, for the pair of lower index.
    - A pair's sortie ends as in BatchedScanEnv (return, depletion, step limit): terminated or
      truncated is True in that step, and the pair is then idle (`live` False: its actions are
      ignored, reward 0, its observation is its last one, it is no longer an obstacle: it landed)
      until every pair of its world has ended. Then the world resets (autoreset=True: in the same
      step, SAME_STEP, terminal observations in `final_obs` where `final_mask`), or stays ended
      until `reset` (autoreset=False; `world_done` tells which).
    - `acted` (R,) marks the rows whose action was applied in the last step (for training losses).

    Randomness only at resets, from the single-pair env's counter-based streams: world row i of an
    env seeded s uses the stream of seed s + i (world draw 0, pair p's spawn draw 1 + p).

    `reset(options=...)`: `world_idx` (N,) index into the worlds for each world row (instead of the
    random draw), `measured` (N, X, Y, Z) bool voxels already measured (a campaign's map; occupied
    voxels are ignored), `launch` (N, K, 4) int leader n, e, u and bearing per pair (instead of the
    spawn draw; must be free, inside and separated). The beam measures from the launch at once.

    Campaign starts (`config.campaign_sorties` = S > 1, with autoreset): when a world's episode ends
    and it has flown fewer than S sorties, it begins its next sortie at once with the map carried
    over: the same world, every pair back at its launch voxel and bearing, fresh batteries, step 0,
    the measured map, coverage and the coarse map of unmeasured volume in `vec` kept (the beam
    measures from the launch again). After S sorties the world draws a new world and launch with an
    empty map. `sortie` (N,) is each world's current sortie (1 = the fresh map), and the episode
    stats carry the `sortie` each ended episode was. No random draw is spent on a continuation.
    `reset()` always starts sortie 1 of a fresh campaign.

    For training (shared-parameter PPO): `active` (N, K) bool says which pairs' actions the next
    `step` applies (see `step` for what an idle pair gets); `snapshot()` / `restore()` copy every
    array that changes while the env runs (`_STATE_ARRAYS`, incl. the random streams), so a step
    after a restore is bit-identical to the step the snapshot was taken before.
    """

    # Every array that changes while the env runs (what snapshot() copies); names whose attribute is
    # None in this env (a path not taken, e.g. the bit words of tall worlds) are skipped. Everything
    # else is derived from the config and the pool, or scratch overwritten before it is read.
    _STATE_ARRAYS = (
        "world_idx",
        "leader_vox",
        "follower_vox",
        "bearing_idx",
        "home_vox",
        "battery_frac",
        "step_idx",
        "live",
        "acted",
        "world_done",
        "world_ended",
        "sortie",
        "reward",
        "terminated",
        "truncated",
        "final_mask",
        "_home_bearing",
        "_lflat",
        "_rtl",
        "_meas_pad",
        "_meas_count",
        "_unmeasured",
        "_ep_reward",
        "_ep_coll",
        "_ep_bound",
        "_ep_sep",
        "_keys",
        "_episode",
        "_win_lflat",
        "_follower_at",
        "_others_at",
    )

    def __init__(
        self,
        config: EnvConfig | None = None,
        num_worlds: int = 1,
        pairs: int | None = None,
        seed: int | None = None,
        *,
        worlds: Sequence[World] | None = None,
        autoreset: bool = True,
        kernel: str = "auto",
    ) -> None:
        cfg = config if config is not None else EnvConfig()
        if kernel not in KERNELS:
            raise EnvError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
        if not isinstance(cfg, EnvConfig):
            raise EnvError(f"config must be an EnvConfig, got {type(cfg).__name__}")
        if not isinstance(num_worlds, int | np.integer) or int(num_worlds) < 1:
            raise EnvError(f"num_worlds must be a positive integer, got {num_worlds!r}")
        k = cfg.pairs if pairs is None else pairs
        if not isinstance(k, int | np.integer) or not 1 <= int(k) <= 64:
            raise EnvError(f"pairs must be an integer in 1..64, got {k!r}")
        if k != cfg.pairs:
            cfg = dataclasses.replace(cfg, pairs=int(k))
        if worlds is not None:
            given = list(worlds)
            if not given or not all(isinstance(w, World) for w in given):
                raise EnvError("worlds must be a non-empty sequence of World")
            if len({w.shape for w in given}) != 1:
                raise EnvError("all worlds must have one shape")
            cfg = config_for_world(cfg, given[0])
            pool = pool_for(cfg, given)
            self._procedural = pool.size > 1
        else:
            try:
                pool = pool_for(cfg)
            except LfscanError as e:
                raise EnvError(f"cannot generate the world pool: {e}") from None
            self._procedural = cfg.procedural and pool.size > 1
        self.config = cfg
        self.pool: WorldPool = pool
        self.worlds = list(pool.worlds)
        self.num_worlds = n = int(num_worlds)
        self.pairs = int(k)
        self.num_envs = n * self.pairs
        self.autoreset = autoreset
        from lfscan_cli.env import swarm_kernels

        if kernel == "numba" and not swarm_kernels.available():
            raise EnvError('kernel="numba" needs numba (pip install numba, or the swarm extra)')
        self.kernel = "numba" if kernel != "numpy" and swarm_kernels.available() else "numpy"
        """The step kernel in use: "numba" or "numpy" (both give the same bits)."""
        self._jit = swarm_kernels if self.kernel == "numba" else None
        self._tables = pool.tables
        self._build_spawns()
        self._alloc()
        self._make_spaces()
        self._seed = seed
        self._seeded = False

    # --- construction -----------------------------------------------------------------------------

    def _build_spawns(self) -> None:
        """Spawn candidates per (world, pair): the single env's, restricted to the pair's north strip."""
        pool, cfg, kk = self.pool, self.config, self.pairs
        x = pool.shape[0]
        if kk == 1:
            self._cand = pool.spawn
            self._cand_start = pool.spawn_start[:, None]
            self._cand_count = pool.spawn_count[:, None]
        else:
            starts = np.zeros((pool.size, kk), dtype=np.int64)
            counts = np.zeros((pool.size, kk), dtype=np.int64)
            cands, total = [], 0
            for wi in range(pool.size):  # construction only
                c = pool.spawn[pool.spawn_start[wi] : pool.spawn_start[wi] + pool.spawn_count[wi]]
                for pk in range(kk):
                    lo, hi = strip_bounds(x, kk, pk, cfg.separation_vox)
                    sel = c[(c[:, 0] >= lo) & (c[:, 0] < hi) & (c[:, 4] >= lo) & (c[:, 4] < hi)]
                    if len(sel) == 0:
                        raise EnvError(
                            f"a world has no launch point for pair {pk + 1} of {kk} in its north strip "
                            f"{lo}..{hi - 1}; use fewer pairs or a larger grid"
                        )
                    cands.append(sel)
                    starts[wi, pk], counts[wi, pk] = total, len(sel)
                    total += len(sel)
            self._cand = np.concatenate(cands)
            self._cand_start, self._cand_count = starts, counts
        t = self._tables
        s = cfg.separation_vox
        r = np.arange(-s + 1, s)
        ball = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        self._sep_ball = ball[(ball * ball).sum(axis=1) < s * s]
        # Every UAV of a pair, now or after this step's move or orbit, is within 1 + |formation| of
        # its leader now: two pairs whose leaders are this far apart cannot come within the separation.
        reach = 1.0 + float(np.sqrt((t.formation * t.formation).sum(axis=1).max()))
        self._near_sq = int(np.ceil(s + 2.0 * reach)) ** 2
        # Beam voxels relative to the leader per bearing, padded like the pool's flat line table.
        lines = pool.step.line_flat.shape[1]
        lo = t.line_offsets
        self._line_vox = np.concatenate([lo, np.repeat(lo[:, -1:], lines - lo.shape[1], axis=1)], axis=1)
        others = np.array([[q for q in range(kk) if q != p] for p in range(kk)], dtype=np.int64)
        self._other_pair = others.reshape(kk, kk - 1)

    def _alloc(self) -> None:
        cfg, pool = self.config, self.pool
        n, kk, r = self.num_worlds, self.pairs, self.num_envs
        w = cfg.window_vox
        c = len(SWARM_CHANNELS)
        self._h = pool.half_window
        self._shape = pool.shape
        self._meas_pad = np.zeros((n, *pool.padded_shape), dtype=bool)
        self._meas_flat = self._meas_pad.reshape(-1)
        self.row_world = np.repeat(np.arange(n, dtype=np.int64), kk)
        self.row_pair = np.tile(np.arange(kk, dtype=np.int64), n)
        self._rows = np.arange(r, dtype=np.int64)
        self._row_mbase = self.row_world * pool.padded_size
        """Each row's world's measured map in `_meas_flat`."""
        self.world_idx = np.zeros(n, dtype=np.int64)
        self._row_wbase = np.zeros(r, dtype=np.int64)
        """Each row's pool world in the pool's flat tables (world_idx[row_world] * padded_size)."""
        self.leader_vox = np.zeros((r, 3), dtype=np.int64)
        self.follower_vox = np.zeros((r, 3), dtype=np.int64)
        self.bearing_idx = np.zeros(r, dtype=np.int64)
        self.home_vox = np.zeros((r, 3), dtype=np.int64)
        self._home_flat = np.zeros(r, dtype=np.int64)
        self.battery_frac = np.ones((r, 2), dtype=np.float32)
        self._battery_start = np.asarray(cfg.battery_start_frac, dtype=np.float32)
        self.step_idx = np.zeros(r, dtype=np.int64)
        self.live = np.zeros(r, dtype=bool)
        self.acted = np.zeros(r, dtype=bool)
        self.world_done = np.zeros(n, dtype=bool)
        self.world_ended = np.zeros(n, dtype=bool)
        """(N,) True for the worlds whose episode ended in the last step (see `step`)."""
        self.sortie = np.ones(n, dtype=np.int64)
        """(N,) each world's current sortie of its campaign, from 1 (see `config.campaign_sorties`)."""
        self._home_bearing = np.zeros(r, dtype=np.int64)
        self._lflat = np.zeros(r, dtype=np.int64)
        self._rtl = np.zeros((r, 2), dtype=np.float64)
        self._meas_count = np.zeros(n, dtype=np.int64)
        self._nb = nb = pool.block_count
        self._unmeasured = np.zeros((n, max(nb, 1) + 1), dtype=np.float64)
        self._ep_reward = np.zeros(r, dtype=np.float64)
        self._ep_coll = np.zeros(r, dtype=np.int64)
        self._ep_bound = np.zeros(r, dtype=np.int64)
        self._ep_sep = np.zeros(r, dtype=np.int64)
        self._keys = np.zeros(n, dtype=np.uint64)
        self._episode = np.zeros(n, dtype=np.uint64)
        size = r * c * w**3
        self._map_flat = np.zeros(size + _SPARE, dtype=np.uint8)
        self._spare_at = size
        self.obs = {
            "map": self._map_flat[:size].reshape(r, c, w, w, w),
            "vec": np.zeros((r, vec_size(cfg)), dtype=np.float32),
        }
        self._map3 = self.obs["map"].reshape(r, c, w**3)
        self._map_base = np.arange(r, dtype=np.int64) * (c * w**3)
        self._follower_base = self._map_base + 2 * w**3
        self._follower_at = self._follower_base.copy()
        """Where in the map buffer each row's follower voxel was last set."""
        self._others_at = np.full((r, 2 * (kk - 1)), size, dtype=np.int64)
        """Where in the map buffer each row's other-pairs voxels were last set (spare: none)."""
        self._win_lflat = np.full(r, -1, dtype=np.int64)
        """Leader flat offset each row's obstacle and measured windows were last built for."""
        self._vec_tmp = np.zeros_like(self.obs["vec"])
        self._vec_row_base = np.arange(r, dtype=np.int64) * self.obs["vec"].shape[1]
        if self._jit is not None:  # windows are byte copies in the compiled kernel
            # The column words (BitWindows keeps the measured ones) when the grid has them: the
            # compiled kernel reads a window's u face from them.
            self._bits = (
                BitWindows(pool, w, self.obs["map"], maps=n) if pool.column_bits is not None else None
            )
            self._bytes = None
            self._meas_words = self._bits.measured_words if self._bits is not None else None
            lines = pool.step.line_flat.shape[1]
            self._hit_row = np.zeros(r * lines, dtype=np.int64)
            self._hit_vox = np.zeros((r * lines, 3), dtype=np.int64)
            self._new_vox = np.zeros(r, dtype=np.int64)
            self._win_args = (
                pool.occupied_flat,
                self._meas_flat.view(np.uint8),
                pool.window_corner,
                int(pool.strides[0]),
                int(pool.strides[1]),
                w,
            )
        elif pool.column_bits is not None:
            self._bits = BitWindows(pool, w, self.obs["map"], maps=n)
            self._bytes = None
            self._meas_words = self._bits.measured_words
        else:
            self._bits = None
            self._bytes = ByteWindows(pool, w, self._meas_flat, n)
            self._meas_words = None
        self.final_obs = {k: np.zeros_like(v) for k, v in self.obs.items()}
        self.final_mask = np.zeros(r, dtype=bool)
        self.reward = np.zeros(r, dtype=np.float32)
        self.terminated = np.zeros(r, dtype=bool)
        self.truncated = np.zeros(r, dtype=bool)
        self._stats: list[dict[str, np.ndarray]] = []
        self._lay = vec_layout(cfg)
        if self._jit is not None:
            self._jit_args = self._pack_jit_args()

    def _pack_jit_args(self) -> tuple:
        """The arrays and constants of the compiled step (`swarm_kernels.step`), in its order; the
        arrays are the env's own (written in place), so this is built once."""
        cfg, pool = self.config, self.pool
        st, t = pool.step, self._tables
        r = self.num_envs
        w = cfg.window_vox
        self._dep_out = np.zeros(r, dtype=bool)
        self._ret_out = np.zeros(r, dtype=bool)
        state = (
            self.leader_vox,
            self.follower_vox,
            self.bearing_idx,
            self.home_vox,
            self._home_flat,
            self._lflat,
            self.battery_frac,
            self._rtl,
            self.step_idx,
            self.live,
            self.acted,
            self._row_wbase,
            self._row_mbase,
            self.row_world,
            self.world_idx,
            self._win_args[1],
            self._meas_count,
            self._unmeasured.reshape(-1),
            self._ep_reward,
            self._ep_coll,
            self._ep_bound,
            self._ep_sep,
            self.reward,
            self.terminated,
            self.truncated,
            self._dep_out,
            self._ret_out,
        )
        nb = self._nb
        # Read-only stand-ins when the coarse map is off: the same array types as the pool's (one
        # compiled specialisation of the kernel, not two).
        no_blocks = np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.float64)
        for arr in no_blocks:
            arr.setflags(write=False)
        tables = (
            pool.voxel_code,
            pool.beam_clear,
            pool.occupied_flat,
            pool.block_of_voxel if nb else no_blocks[0],
            pool.free_count,
            pool.block_inv_volume if nb else no_blocks[1],
        )
        steps = (
            st.delta_flat,
            st.formation_flat,
            st.move_boundary,
            st.move_collision,
            st.move_free,
            st.is_move,
            st.is_orbit,
            st.orbit_dir,
            st.arc_flat,
            st.line_flat,
            st.line_valid,
            self._line_vox,
            st.follower_obs,
            ACTION_DELTA_VOX.astype(np.int64),
            ACTION_BEARING_STEP.astype(np.int64),
            t.formation,
            t.step_drain_frac,
            t.arc_cost_frac,
            t.rates,
            st.inv_shape,
            st.inv_shape_m1,
        )
        floats = np.array(
            [
                cfg.r_scan,
                cfg.r_collision,
                cfg.r_boundary,
                cfg.r_battery,
                cfg.r_energy,
                cfg.r_return,
                cfg.r_separation,
                cfg.battery_reserve_frac,
                st.inv_diag,
            ],
            dtype=np.float64,
        )
        lay = self._lay
        names = ("battery", "bearing_onehot", "home_offset", "home_dist", "position", "step_frac")
        names += ("battery_margin", "coverage", "coarse_unmeasured")
        ints = np.array(
            [
                self.pairs,
                cfg.max_steps,
                cfg.separation_vox**2,
                self._near_sq,
                nb,
                w,
                self._h,
                pool.window_corner,
                int(pool.strides[0]),
                int(pool.strides[1]),
                self._spare_at,
            ]
            + [lay[k].start for k in names],
            dtype=np.int64,
        )
        obs = (
            self._map_flat,
            self._map_base,
            self._win_lflat,
            self._follower_at,
            self._others_at,
            self.obs["vec"],
        )
        lines = st.line_flat.shape[1]
        scratch = (
            np.zeros(r, dtype=bool),
            np.zeros(r, dtype=bool),
            np.zeros(r, dtype=bool),
            np.zeros(r, dtype=np.int64),
            np.zeros(r, dtype=np.int64),
            np.zeros(r, dtype=bool),
            np.zeros((r, 2), dtype=np.float64),
            np.zeros(r, dtype=np.int64),
            self._hit_row,
            self._hit_vox,
            np.zeros(2 * w**3, dtype=np.uint8),
            self._rows,
        )
        assert len(self._hit_row) == r * lines
        _, yp, zp = pool.padded_shape
        if self._bits is None:  # stand-ins of the same types
            none = np.zeros(1, dtype=np.uint32)
            words = (False, none, none.copy(), none.copy(), zp, yp)
        else:
            bd = self._bits.dtype
            bit_of_u = np.ones(1, dtype=bd) << np.arange(zp, dtype=bd)
            words = (True, pool.column_bits, self._bits.measured_words.reshape(-1), bit_of_u, zp, yp)
        return state, tables, steps, floats, ints, obs, scratch, words

    def _make_spaces(self) -> None:
        from gymnasium import spaces
        from gymnasium.vector.utils import batch_space

        w = self.config.window_vox
        self.single_observation_space = spaces.Dict(
            {
                "map": spaces.Box(0, 1, shape=(len(SWARM_CHANNELS), w, w, w), dtype=np.uint8),
                "vec": spaces.Box(-1.0, 1.0, shape=(vec_size(self.config),), dtype=np.float32),
            }
        )
        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    # --- public API -------------------------------------------------------------------------------

    @property
    def _pool_occ(self) -> np.ndarray:
        """(M, X, Y, Z) bool occupancy of the pool's worlds."""
        return self.pool.occupied

    @property
    def free_count(self) -> np.ndarray:
        """(N,) free voxels of each world row's current world."""
        return self.pool.free_count[self.world_idx]

    @property
    def measured_count(self) -> np.ndarray:
        """(N,) voxels of each world measured so far (by all its pairs, incl. a given start map)."""
        return self._meas_count

    @property
    def coverage(self) -> np.ndarray:
        """(N,) measured free voxels / free voxels per world row."""
        return self._meas_count / self.free_count

    def measured(self) -> np.ndarray:
        """(N, X, Y, Z) bool copy of every world's measured map."""
        h = self._h
        x, y, z = self._shape
        return self._meas_pad[:, h : h + x, h : h + y, h : h + z].copy()

    @property
    def state(self) -> ScanState:
        """A ScanState of the R pairs for the policies (fresh copies, built at each access).

        `occupied` is the world plus, around every UAV of the other pairs still flying, the voxels
        closer than the separation: a policy's valid-action mask then steers clear of the other pairs
        as of obstacles. `measured` is the world's shared map.
        """
        h = self._h
        x, y, z = self._shape
        occ = self.pool.occupied[self.world_idx[self.row_world]]
        if self.pairs > 1:
            rows, pts = self._others_points(self.live, self._sep_ball)
            inside = np.all((pts >= 0) & (pts < np.asarray(self._shape)), axis=1)
            occ[rows[inside], pts[inside, 0], pts[inside, 1], pts[inside, 2]] = True
        meas = self._meas_pad[:, h : h + x, h : h + y, h : h + z][self.row_world]
        return ScanState(
            occupied=occ,
            measured=meas,
            leader_vox=self.leader_vox,
            follower_vox=self.follower_vox,
            bearing_idx=self.bearing_idx,
            home_vox=self.home_vox,
            battery_frac=self.battery_frac,
            step_idx=self.step_idx,
            spacing_vox=self.config.spacing_vox,
        )

    def action_masks(self) -> np.ndarray:
        """(R, 9) bool: actions not blocked by terrain, the grid or (now) another pair's separation."""
        from lfscan_cli.env.observation import valid_action_mask

        return valid_action_mask(self.state, self.config)

    @property
    def active(self) -> np.ndarray:
        """(N, K) bool: the pairs still flying their sortie, whose actions the next `step` applies.

        False for a pair whose sortie ended (returned, depleted or truncated) while other pairs of
        its world still fly; all True again once the world has reset. A read-only view that
        follows the env (copy it to keep the mask of one step).
        """
        v = self.live.reshape(self.num_worlds, self.pairs)[...]
        v.flags.writeable = False
        return v

    def snapshot(self) -> dict[str, Any]:
        """Copies of everything that changes while the env runs: the `_STATE_ARRAYS` by name, plus
        "obs.map", "obs.vec" and the scalar "seeded". `restore(snapshot)` puts them back exactly.
        Not in it: the queue of ended sorties' stats (pop them first) and `final_obs` (meaningful
        only where the last step's `final_mask` is set, and rewritten there by every step)."""
        out: dict[str, Any] = {name: arr.copy() for name, arr in self._state_items()}
        out["obs.map"] = self.obs["map"].copy()
        out["obs.vec"] = self.obs["vec"].copy()
        out["seeded"] = bool(self._seeded)
        return out

    def restore(self, snapshot: dict[str, Any]) -> None:
        """Put a `snapshot()` back in place (the arrays and views such as `obs` stay the same objects).

        Raises EnvError naming the first array that is missing or has another shape or dtype (a
        snapshot of an env with another config, world count or pair count).
        """
        targets = dict(self._state_items())
        targets["obs.map"] = self.obs["map"]
        targets["obs.vec"] = self.obs["vec"]
        for name, target in targets.items():
            saved = snapshot.get(name)
            if not isinstance(saved, np.ndarray):
                raise EnvError(f"the swarm env snapshot lacks {name}")
            if saved.shape != target.shape or saved.dtype != target.dtype:
                raise EnvError(
                    f"the swarm env snapshot's {name} is {saved.dtype} {saved.shape}, this env needs "
                    f"{target.dtype} {target.shape}"
                )
        widx = snapshot["world_idx"]
        if widx.size and (widx.min() < 0 or widx.max() >= len(self.worlds)):
            raise EnvError("the swarm env snapshot's world_idx is outside this env's worlds")
        for name, target in targets.items():
            target[...] = snapshot[name]
        self._derive_rows(self._rows)
        if self._bits is not None:  # the numpy kernel's bit words, from the map (so either kernel restores)
            self._bits.set_maps(np.arange(self.num_worlds), self._meas_pad)
        self._seeded = bool(snapshot.get("seeded", True))
        self._stats.clear()

    def _state_items(self) -> list[tuple[str, np.ndarray]]:
        return [(k, getattr(self, k)) for k in self._STATE_ARRAYS if getattr(self, k) is not None]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> dict[str, np.ndarray]:
        """Start a new sortie of every pair of every world (see the class docstring for `options`).

        Always sortie 1 of a fresh campaign (`sortie` is 1 for every world), whatever the options.
        """
        if seed is not None or not self._seeded:
            s = seed if seed is not None else self._seed
            if s is None:
                s = int(np.random.SeedSequence().entropy) % (1 << 63)  # type: ignore[arg-type]
            if not isinstance(s, int | np.integer) or isinstance(s, bool) or s < 0:
                raise EnvError(f"seed must be a non-negative integer, got {s!r}")
            self._keys[:] = stream_keys(int(s), self.num_worlds)
            self._episode[:] = 0
            self._seeded = True
        opts = dict(options or {})
        unknown = set(opts) - {"world_idx", "measured", "launch"}
        if unknown:
            raise EnvError(f"unknown reset option(s) {sorted(unknown)}; known: world_idx, measured, launch")
        self._stats.clear()
        self.final_mask[:] = False
        self._reset_worlds(np.arange(self.num_worlds, dtype=np.int64), **opts)
        self._write_rows(self._rows)
        return self.obs

    def step(self, actions) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """Advance every flying pair by one action; returns (obs, reward, terminated, truncated) buffers.

        `actions` (R,) int in 0..8, one per row (row r = pair r % K of world r // K); every row needs
        a valid action, but only the rows `active` before the call act (`acted` (R,) tells which,
        after the call: it is `active` as it was before it).
        - A row that acted: reward as in the class docstring; terminated or truncated True in the
          step its sortie ends; obs its next observation (when its world reset in this step: the
          first of the world's next episode, the terminal one in `final_obs` where `final_mask`).
        - An idle row (its sortie ended earlier, other pairs of its world still fly): reward 0.0,
          terminated = truncated = False, final_mask False, no stats; its obs stays the one it ended
          with (its terminal observation) until its world resets. A PPO loss drops these rows
          (mask with `acted`, or `active` read before the step): they are no transitions.
        - Done is per world: `world_ended` (N,) is True in the step the world's last flying pair
          ended (every pair's terminated or truncated was True once in this episode). With
          autoreset the world has then already begun its next episode (the next sortie of its
          campaign, or a fresh world) and all its pairs are `active` again; without, it stays
          ended (`world_done`) until `reset`. For a per-pair trajectory, the row's own
          terminated / truncated step is its end; its next acted step is the start of the next.
        """
        if not self._seeded:
            raise EnvError("call reset() before step()")
        a = self._check_actions(actions)
        if self._jit is not None:
            self.world_ended[:] = False
            any_ended = self._jit.step(np.ascontiguousarray(a), *self._jit_args)
            np.logical_or(self.terminated, self.truncated, out=self.final_mask)
            if any_ended:
                self._end_sorties(self.final_mask.copy(), self._dep_out, self._ret_out)
            return self.obs, self.reward, self.terminated, self.truncated
        cfg, pool = self.config, self.pool
        st = pool.step
        kk = self.pairs
        live = self.live
        all_live = bool(live.all())
        np.copyto(self.acted, live)
        self.world_ended[:] = False
        code = pool.voxel_code
        wbase = self._row_wbase
        lflat = self._lflat
        bearing = self.bearing_idx

        # Moves and orbits, for every row (an idle row's outcome is masked out below).
        leader_next, boundary, collision, move_ok, orbit_ok = motion(st, code, wbase, lflat, bearing, a)
        is_ret = a == RETURN
        if not all_live:
            move_ok &= live
            orbit_ok &= live
            is_ret &= live
            boundary *= live
            collision *= live
        sep_block = None
        if kk > 1:
            sep_block = self._separation_blocks(a, move_ok, orbit_ok, is_ret)
            move_ok &= ~sep_block
            orbit_ok &= ~sep_block
        drain = step_drain_frac(pool.tables, a, move_ok | orbit_ok, bearing, self._rtl)

        # Apply the motion (idle rows: no move, no orbit, no return, no drain).
        self.leader_vox += st.move_delta[a * 2 + move_ok]
        if is_ret.any():
            np.copyto(self.leader_vox, self.home_vox, where=is_ret[:, None])
            np.copyto(lflat, self._home_flat, where=is_ret)
        np.copyto(lflat, leader_next, where=move_ok)
        bearing += ACTION_BEARING_STEP[a] * orbit_ok
        bearing %= NUM_BEARINGS
        np.add(self.leader_vox, pool.tables.formation[bearing], out=self.follower_vox)
        if all_live:
            self.battery_frac -= drain.astype(np.float32)
        else:
            np.subtract(
                self.battery_frac, drain.astype(np.float32), out=self.battery_frac, where=live[:, None]
            )

        new_vox, hits = self._measure(None, skip=is_ret if all_live else is_ret | ~live)

        self._rtl[:] = rtl_cost_frac_from_rates(self.leader_vox, self.home_vox, pool.tables.rates)
        need = self._rtl + cfg.battery_reserve_frac
        need[is_ret] = 0.0
        n_depleted = _row_counts(self.battery_frac < need)
        np.maximum(self.battery_frac, 0.0, out=self.battery_frac)
        if not all_live:
            n_depleted *= live
        depleted = n_depleted > 0
        rew = (
            cfg.r_scan * new_vox
            - cfg.r_collision * collision
            - cfg.r_boundary * boundary
            - cfg.r_battery * n_depleted
            - cfg.r_energy * (drain[:, 0] + drain[:, 1])
            + cfg.r_return * (is_ret & ~depleted)
        )
        if sep_block is not None:
            rew = rew - cfg.r_separation * sep_block
        if not all_live:
            rew[~live] = 0.0
        self.reward[:] = rew
        self.step_idx += live
        np.logical_or(is_ret, depleted, out=self.terminated)
        np.logical_and(~self.terminated, self.step_idx >= cfg.max_steps, out=self.truncated)
        if not all_live:
            self.truncated &= live
        self._ep_reward += rew
        self._ep_coll += collision
        self._ep_bound += boundary
        if sep_block is not None:
            self._ep_sep += sep_block

        ended = self.terminated | self.truncated
        any_ended = bool(ended.any())
        if any_ended:
            live &= ~ended
        self._update_obs(all_live, hits)
        self.final_mask[:] = ended
        if any_ended:
            self._end_sorties(ended, depleted, is_ret & ~depleted)
        return self.obs, self.reward, self.terminated, self.truncated

    def _end_sorties(self, ended: np.ndarray, depleted: np.ndarray, returned: np.ndarray) -> None:
        """After a step: record the sorties that `ended`, keep their terminal obs, and start the next
        episode (next campaign sortie or a fresh world) of every world none of whose pairs flies."""
        kk = self.pairs
        er = np.flatnonzero(ended)
        self._record(er, depleted[er], returned[er])
        self.final_obs["map"][er] = self.obs["map"][er]
        self.final_obs["vec"][er] = self.obs["vec"][er]
        done_w = ~self.live.reshape(self.num_worlds, kk).any(axis=1) & ~self.world_done
        self.world_done |= done_w
        self.world_ended[:] = done_w
        if self.autoreset and done_w.any():
            wr = np.flatnonzero(done_w)
            more = self.sortie[wr] < self.config.campaign_sorties
            if more.any():
                self._next_sortie(wr[more])
            if not more.all():
                self._reset_worlds(wr[~more])
            self._write_rows((wr[:, None] * kk + np.arange(kk)).reshape(-1))

    def pop_episode_stats(self) -> dict[str, np.ndarray]:
        """Metrics of the sorties ended since the last call, one row per pair (SWARM_STAT_KEYS).

        coverage and measured_vox are the pair's world's (all pairs) when the pair's sortie ended;
        sortie is the campaign sortie it was (1 = a fresh map).
        """
        if not self._stats:
            out = {k: np.zeros((0,), dtype=dt) for k, dt in _STAT_DTYPES.items()}
        else:
            out = {k: np.concatenate([s[k] for s in self._stats]) for k in SWARM_STAT_KEYS}
        self._stats.clear()
        return out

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
            raise EnvError(f"action {lo if lo < 0 else hi} out of range 0..{NUM_ACTIONS - 1}")
        return a.astype(np.int64, copy=False)

    def _separation_blocks(self, a, move_ok, orbit_ok, is_ret) -> np.ndarray:
        """(R,) bool: the row's move or orbit would end closer than the separation to another pair.

        Against every UAV of the world's other pairs still flying (not returning this step), where
        it is and where it is moving. Only pairs whose leaders are near enough to meet are tested
        exactly (an (N, K, K) leader distance first).
        """
        n, kk = self.num_worlds, self.pairs
        tries = move_ok | orbit_ok
        present = self.live & ~is_ret
        lead = self.leader_vox.reshape(n, kk, 1, 3)
        d = lead - lead.reshape(n, 1, kk, 3)
        d *= d
        near = d.sum(axis=3) < self._near_sq  # (N, K p, K q)
        near &= tries.reshape(n, kk, 1) & present.reshape(n, 1, kk)
        near.reshape(n, kk * kk)[:, :: kk + 1] = False  # not against itself
        wi, pi, qi = np.nonzero(near)
        blocked = np.zeros(self.num_envs, dtype=bool)
        if len(wi) == 0:
            return blocked
        rows = np.stack([wi * kk + pi, wi * kk + qi])  # (2, M): p, q
        t = self._tables
        new_lead = self.leader_vox[rows] + ACTION_DELTA_VOX[a[rows]] * move_ok[rows][..., None]
        new_b = (self.bearing_idx[rows] + ACTION_BEARING_STEP[a[rows]] * orbit_ok[rows]) % NUM_BEARINGS
        new_foll = new_lead + t.formation[new_b]
        mine = np.stack([new_lead[0], new_foll[0]], axis=1)  # (M, 2, 3)
        theirs = np.stack(
            [self.leader_vox[rows[1]], self.follower_vox[rows[1]], new_lead[1], new_foll[1]], axis=1
        )  # (M, 4, 3)
        dd = mine[:, :, None, :] - theirs[:, None, :, :]
        dd *= dd
        close = (dd.sum(axis=3) < self.config.separation_vox**2).any(axis=(1, 2))
        blocked[rows[0][close]] = True
        return blocked

    def _measure(self, rows: np.ndarray | None, skip: np.ndarray | None = None):
        """Mark the clear beams of `rows` (None = every row) measured in their world's map.

        Returns (new voxels per row, hits): hits (row, (n, e, u) voxel) of the new voxels, rows as
        global row numbers. Two pairs of a world measuring one voxel in the same step: it counts
        once, for the lower row (the lower pair).
        """
        pool, st = self.pool, self.pool.step
        if self._jit is not None:
            rr = self._rows if rows is None else rows
            sk = np.zeros(len(rr), dtype=bool) if skip is None else skip
            count = self._new_vox[: len(rr)]
            nh = self._jit.measure(
                rr,
                sk,
                self.bearing_idx,
                self._lflat,
                self.leader_vox,
                self._row_wbase,
                self._row_mbase,
                self.row_world,
                pool.beam_clear,
                st.line_flat,
                st.line_valid,
                self._line_vox,
                self._win_args[1],
                self._meas_count,
                pool.block_of_voxel if self._nb else self._jit_args[1][3],
                self._nb,
                self._unmeasured.reshape(-1),
                count,
                self._hit_row,
                self._hit_vox,
                self._jit_args[-1],
            )
            return count.copy(), (self._hit_row[:nh], self._hit_vox[:nh])
        sel = slice(None) if rows is None else rows
        b = self.bearing_idx[sel]
        lf = self._lflat[sel]
        clear = (pool.beam_clear[self._row_wbase[sel] + lf] >> b.astype(np.uint8)) & np.uint8(1)
        if skip is not None:
            clear[skip] = 0
        line = st.line_flat[b] + lf[:, None]
        cells = self._row_mbase[sel, None] + line
        new = np.greater(st.line_valid[b], self._meas_flat[cells])
        new &= clear.view(bool)[:, None]
        fi = np.flatnonzero(new)
        line_len = new.shape[1]
        hit = cells.reshape(-1)[fi]
        hit_row = fi // line_len
        if self.pairs > 1 and len(hit) > 1:
            _, first = np.unique(hit, return_index=True)
            if len(first) < len(hit):
                first.sort()
                fi, hit, hit_row = fi[first], hit[first], hit_row[first]
        self._meas_flat[hit] = True
        if self._bits is not None:
            if self.pairs > 1:
                self._bits.mark_shared(hit)
            else:
                self._bits.mark(hit)
        k = len(b)
        count = np.bincount(hit_row, minlength=k)
        grow = hit_row if rows is None else rows[hit_row]
        hw = self.row_world[grow]
        self._meas_count += np.bincount(hw, minlength=self.num_worlds)
        nb = self._nb
        if nb:
            blk = pool.block_of_voxel[line.reshape(-1)[fi]]
            np.subtract.at(self._unmeasured.reshape(-1), hw * (nb + 1) + blk, 1.0)
        vox = self.leader_vox[grow] + self._line_vox[b[hit_row], fi - hit_row * line_len]
        return count, (grow, vox)

    def _update_obs(self, all_live: bool, hits) -> None:
        """A step's observation update of the rows that acted (`acted`); idle rows keep theirs."""
        w = self.config.window_vox
        h = self._h
        acted = self.acted
        rows = None if all_live else np.flatnonzero(acted)
        sel = slice(None) if rows is None else rows
        lf = self._lflat[sel]
        # Obstacle and measured windows: rebuilt where the leader moved ...
        moved = lf != self._win_lflat[sel]
        mrows = np.flatnonzero(moved) if rows is None else rows[moved]
        if len(mrows):
            self._build_windows(mrows, all_rows=rows is None and len(mrows) == self.num_envs)
        # ... elsewhere just the step's new voxels of the world inside the window.
        hit_row, vox = hits
        if len(hit_row):
            kk = self.pairs
            if kk == 1:
                rr = hit_row
                rel = vox - self.leader_vox[rr] + h
            else:
                rr = (self.row_world[hit_row] * kk)[:, None] + np.arange(kk)  # (H, K) rows of the world
                rel = vox[:, None, :] - self.leader_vox[rr] + h  # (H, K, 3)
                inside = np.all((rel >= 0) & (rel < w), axis=2) & acted[rr]
                rr, rel = rr[inside], rel[inside]
            self._map_flat[self._map_base[rr] + w**3 + (rel[:, 0] * w + rel[:, 1]) * w + rel[:, 2]] = 1
        # Follower channel: clear last step's voxel, set this one (after the windows' spill).
        fat = self._follower_at[sel]
        self._map_flat[fat] = 0
        fat = self._follower_base[sel] + self.pool.step.follower_obs[self.bearing_idx[sel]]
        self._map_flat[fat] = 1
        self._follower_at[sel] = fat
        if self.pairs > 1:
            self._write_others(self._rows if rows is None else rows, clear=True)
        if rows is None:
            self._write_vec(self.obs["vec"], None)
        else:
            self._write_vec(self._vec_tmp, None)
            np.copyto(self.obs["vec"], self._vec_tmp, where=acted[:, None])

    def _build_windows(self, rows: np.ndarray, *, all_rows: bool = False) -> None:
        """Obstacle and measured channels of `rows` from the current state."""
        if self._jit is not None:
            self._jit.build_windows(
                rows,
                self._lflat,
                self._row_wbase,
                self._row_mbase,
                *self._win_args,
                self._map_flat,
                self._map_base,
            )
            self._win_lflat[rows] = self._lflat[rows]
            return
        start = self._lflat[rows] - self.pool.window_corner
        wrow = self.row_world[rows]
        if self._bits is not None:
            self._bits.build(rows, start, self.world_idx[wrow], all_rows=all_rows, map_rows=wrow)
        else:
            occ, meas = self._bytes.windows(wrow, start, self.world_idx[wrow])
            self._map3[rows, 0] = occ.reshape(len(rows), -1)
            self._map3[rows, 1] = meas.reshape(len(rows), -1)
        self._win_lflat[rows] = self._lflat[rows]

    def _write_rows(self, rows: np.ndarray) -> None:
        """Rewrite the whole observation of `rows` from the current state (resets)."""
        if len(rows) == 0:
            return
        self._build_windows(rows, all_rows=len(rows) == self.num_envs)
        self._map3[rows, 2] = 0
        fat = self._follower_base[rows] + self.pool.step.follower_obs[self.bearing_idx[rows]]
        self._map_flat[fat] = 1
        self._follower_at[rows] = fat
        if self.pairs > 1:
            self._map3[rows, 3] = 0
            self._write_others(rows, clear=False)
        vec = np.empty((len(rows), self.obs["vec"].shape[1]), dtype=np.float32)
        self._write_vec(vec, rows)
        self.obs["vec"][rows] = vec

    def _write_others(self, rows: np.ndarray, *, clear: bool) -> None:
        """Channel 3 of `rows`: the leaders and followers of the world's other pairs still flying."""
        w = self.config.window_vox
        kk = self.pairs
        if clear:
            self._map_flat[self._others_at[rows]] = 0
        q = (self.row_world[rows] * kk)[:, None] + self._other_pair[self.row_pair[rows]]  # (m, K-1)
        pos = np.stack([self.leader_vox[q], self.follower_vox[q]], axis=2)  # (m, K-1, 2, 3)
        rel = pos - (self.leader_vox[rows] - self._h)[:, None, None, :]
        ok = np.all((rel >= 0) & (rel < w), axis=3) & self.live[q][:, :, None]
        at = (
            (self._map_base[rows] + 3 * w**3)[:, None, None]
            + (rel[..., 0] * w + rel[..., 1]) * w
            + rel[..., 2]
        )
        at = np.where(ok, at, self._spare_at).reshape(len(rows), -1)
        self._map_flat[at] = 1
        self._others_at[rows] = at

    def _derive_rows(self, rows: np.ndarray) -> None:
        """The per-row copies of world and home that the step reads (from world_idx, home_vox)."""
        self._row_wbase[rows] = self.world_idx[self.row_world[rows]] * self.pool.padded_size
        self._home_flat[rows] = (self.home_vox[rows] + self._h) @ self.pool.strides

    def _write_vec(self, out: np.ndarray, rows: np.ndarray | None) -> None:
        """The vec features of `rows` (None = every row) into `out`: BatchedScanEnv's float operations
        (float64 math, one rounding to float32), the coverage and coarse map of the row's world."""
        sel = slice(None) if rows is None else rows
        lay = self._lay
        pool, st = self.pool, self.pool.step
        wrow = self.row_world[sel]
        leader = self.leader_vox[sel]
        d = self.home_vox[sel] - leader
        out[:, lay["battery"]] = self.battery_frac[sel]
        onehot = lay["bearing_onehot"]
        out[:, onehot] = 0.0
        out.reshape(-1)[self._vec_row_base[: len(out)] + onehot.start + self.bearing_idx[sel]] = 1.0
        np.multiply(d, st.inv_shape, out=out[:, lay["home_offset"]])
        np.multiply(np.sqrt(np.einsum("ij,ij->i", d, d)), st.inv_diag, out=out[:, lay["home_dist"].start])
        np.multiply(leader, st.inv_shape_m1, out=out[:, lay["position"]])
        out[:, lay["step_frac"].start] = np.minimum(self.step_idx[sel] * (1.0 / self.config.max_steps), 1.0)
        np.clip(self.battery_frac[sel] - self._rtl[sel], -1.0, 1.0, out=out[:, lay["battery_margin"]])
        np.divide(
            self._meas_count[wrow], pool.free_count[self.world_idx[wrow]], out=out[:, lay["coverage"].start]
        )
        if self._nb:
            np.multiply(
                self._unmeasured[wrow, : self._nb],
                pool.block_inv_volume,
                out=out[:, lay["coarse_unmeasured"]],
            )

    def _reset_worlds(self, wr: np.ndarray, world_idx=None, measured=None, launch=None) -> None:
        """New episodes (sortie 1) of the worlds `wr`: world and launch drawn (or given), the map given or empty."""
        kk = self.pairs
        nw = len(wr)
        pool = self.pool
        keys, ep = self._keys[wr], self._episode[wr]
        draws = np.arange(kk + 1, dtype=np.uint64)
        if world_idx is not None:
            widx = np.asarray(world_idx, dtype=np.int64).reshape(-1)
            if widx.shape != (nw,) or widx.min() < 0 or widx.max() >= pool.size:
                raise EnvError(f"world_idx must be {nw} indices into {pool.size} worlds")
            u_spawn = uniform(keys, ep, draws[1:]) if kk > 1 else uniform(keys, ep, 1)[:, None]
        elif self._procedural:
            u = uniform(keys, ep, draws)
            widx = np.minimum((u[:, 0] * pool.size).astype(np.int64), pool.size - 1)
            u_spawn = u[:, 1:]
        else:
            widx = np.zeros(nw, dtype=np.int64)
            u_spawn = uniform(keys, ep, draws[1:]) if kk > 1 else uniform(keys, ep, 1)[:, None]
        self._episode[wr] += np.uint64(1)
        self.world_idx[wr] = widx
        rows = (wr[:, None] * kk + np.arange(kk)).reshape(-1)
        if launch is not None:
            c = np.asarray(launch, dtype=np.int64)
            if c.shape != (nw, kk, 4):
                raise EnvError(f"launch must have shape ({nw}, {kk}, 4), got {c.shape}")
            c = c.reshape(-1, 4).copy()
            c[:, 3] %= NUM_BEARINGS
            self._check_launch(rows, widx, c)
        else:
            cnt = self._cand_count[widx]  # (nw, K)
            pick = self._cand_start[widx] + np.minimum((u_spawn * cnt).astype(np.int64), cnt - 1)
            c = self._cand[pick.reshape(-1)]
        lead, bear = c[:, 0:3], c[:, 3]
        self.leader_vox[rows] = lead
        self.home_vox[rows] = lead
        self.bearing_idx[rows] = bear
        self._home_bearing[rows] = bear
        self.follower_vox[rows] = lead + self._tables.formation[bear]
        self._lflat[rows] = (lead + self._h) @ pool.strides
        self._derive_rows(rows)
        self.sortie[wr] = 1
        self._start_rows(rows, wr)
        h = self._h
        x, y, z = self._shape
        self._meas_pad[wr] = False
        m = None
        if measured is not None:
            m = np.asarray(measured, dtype=bool)
            if m.shape != (nw, x, y, z):
                raise EnvError(f"measured must have shape ({nw}, {x}, {y}, {z}), got {m.shape}")
            m = m & ~pool.occupied[widx]
            self._meas_pad[wr, h : h + x, h : h + y, h : h + z] = m
            self._meas_count[wr] = m.reshape(nw, -1).sum(axis=1)
        else:
            self._meas_count[wr] = 0
        if self._bits is not None:
            if m is not None:
                self._bits.set_maps(wr, self._meas_pad[wr])
            else:
                self._bits.clear(wr)
        nb = self._nb
        if nb:
            unm = pool.block_free[widx].copy()
            if m is not None:
                blk = pool.block_of_voxel.reshape(pool.padded_shape)[h : h + x, h : h + y, h : h + z]
                ids = (np.arange(nw)[:, None] * nb + blk.reshape(1, -1)).reshape(-1)
                unm -= np.bincount(ids, weights=m.reshape(-1), minlength=nw * nb).reshape(nw, nb)
            self._unmeasured[wr, :nb] = unm
            self._unmeasured[wr, nb] = 0.0
        self._measure(rows)

    def _next_sortie(self, wr: np.ndarray) -> None:
        """Worlds `wr` begin their next campaign sortie: launch again, fresh batteries, the map kept."""
        kk = self.pairs
        rows = (wr[:, None] * kk + np.arange(kk)).reshape(-1)
        self.sortie[wr] += 1
        self.leader_vox[rows] = self.home_vox[rows]
        self.bearing_idx[rows] = self._home_bearing[rows]
        self.follower_vox[rows] = self.home_vox[rows] + self._tables.formation[self._home_bearing[rows]]
        self._lflat[rows] = self._home_flat[rows]
        self._start_rows(rows, wr)
        self._measure(rows)

    def _start_rows(self, rows: np.ndarray, wr: np.ndarray) -> None:
        """Fresh batteries and episode counters for `rows` (all pairs of the worlds `wr`)."""
        self.battery_frac[rows] = self._battery_start
        self.step_idx[rows] = 0
        self._rtl[rows] = 0.0
        self.live[rows] = True
        self.world_done[wr] = False
        self._ep_reward[rows] = 0.0
        self._ep_coll[rows] = 0
        self._ep_bound[rows] = 0
        self._ep_sep[rows] = 0

    def _check_launch(self, rows: np.ndarray, widx: np.ndarray, c: np.ndarray) -> None:
        shape = np.asarray(self._shape)
        occ = self.pool.occupied[np.repeat(widx, self.pairs)]
        lead = c[:, 0:3]
        foll = lead + self._tables.formation[c[:, 3]]
        for name, v in (("leader", lead), ("follower", foll)):
            inside = np.all((v >= 0) & (v < shape), axis=1)
            cl = np.clip(v, 0, shape - 1)
            if not (inside & ~occ[np.arange(len(v)), cl[:, 0], cl[:, 1], cl[:, 2]]).all():
                raise EnvError(f"cannot launch: a {name} voxel is outside the grid or occupied")
        if self.pairs > 1:
            p4 = np.stack([lead, foll], axis=1).reshape(-1, self.pairs, 2, 3)
            d = p4[:, :, None, :, None, :] - p4[:, None, :, None, :, :]
            close = ((d * d).sum(-1) < self.config.separation_vox**2).any(axis=(3, 4))
            close &= ~np.eye(self.pairs, dtype=bool)[None]
            if close.any():
                raise EnvError("cannot launch: two pairs closer than the separation")

    def _record(self, rows: np.ndarray, depleted: np.ndarray, returned: np.ndarray) -> None:
        wrow = self.row_world[rows]
        self._stats.append(
            {
                "env_idx": rows.copy(),
                "world_row": wrow,
                "pair_idx": self.row_pair[rows],
                "world_idx": self.world_idx[wrow],
                "sortie": self.sortie[wrow],
                "coverage": self._meas_count[wrow] / self.pool.free_count[self.world_idx[wrow]],
                "reward": self._ep_reward[rows].copy(),
                "steps": self.step_idx[rows].copy(),
                "collisions": self._ep_coll[rows].copy(),
                "boundary_hits": self._ep_bound[rows].copy(),
                "separation_blocks": self._ep_sep[rows].copy(),
                "battery_leader": self.battery_frac[rows, 0].astype(np.float64),
                "battery_follower": self.battery_frac[rows, 1].astype(np.float64),
                "depleted": depleted.copy(),
                "returned_home": returned.copy(),
                "truncated": self.truncated[rows].copy(),
                "measured_vox": self._meas_count[wrow].copy(),
            }
        )

    def _others_points(self, present: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, voxel) of every other present pair's UAV plus `offsets`, for every row (K > 1)."""
        n, kk = self.num_worlds, self.pairs
        pos = np.stack([self.leader_vox, self.follower_vox], axis=1).reshape(n, kk, 2, 3)
        ok = present.reshape(n, 1, kk) & ~np.eye(kk, dtype=bool)[None]  # (N, K row, K other)
        wi, ki, oi = np.nonzero(ok)
        row = wi * kk + ki
        pts = pos[wi, oi]  # (M, 2, 3)
        pts = pts[:, :, None, :] + offsets[None, None]  # (M, 2, B, 3)
        return np.repeat(row, pts.shape[1] * pts.shape[2]), pts.reshape(-1, 3)
