"""Several leader-follower pairs per world: N worlds x K pairs in numpy arrays, no Python loop over pairs.

The pair axis of DESIGN.md ("arrays gain a pair axis after the world axis"): row r = world r // K, pair
r % K. A pair is one agent with its own observation; the measured map belongs to the world. With
K = 1 this env is the single-pair BatchedScanEnv step for step (same streams, same spawns, same
rewards; the observation has one more channel, always empty for K = 1): `tests/env/test_swarm.py`
checks that, and checks K > 1 against the slow reference `env/swarm_reference.py`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX, NUM_ACTIONS, RETURN
from lfscan_cli.env.battery import rtl_cost_frac_from_rates, step_drain_frac
from lfscan_cli.env.config import EnvConfig, config_for_world
from lfscan_cli.env.observation import coarse_block_count, coarse_block_index, vec_layout, vec_size
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.tables import make_tables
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
_OCCUPIED, _OUTSIDE = 1, 2


def _pool_helpers():
    # The world pool, the reset streams and the spawn rule are the single-pair env's, so that K = 1
    # reproduces it exactly.
    from lfscan_cli.env.pool import spawn_candidates, world_pool
    from lfscan_cli.env.rng import stream_keys, uniform

    return world_pool, stream_keys, uniform, spawn_candidates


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
        "_meas_bits",
        "_meas_count",
        "_unmeasured",
        "_ep_reward",
        "_ep_coll",
        "_ep_bound",
        "_ep_sep",
        "_keys",
        "_episode",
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
    ) -> None:
        cfg = config if config is not None else EnvConfig()
        if not isinstance(cfg, EnvConfig):
            raise EnvError(f"config must be an EnvConfig, got {type(cfg).__name__}")
        if not isinstance(num_worlds, int | np.integer) or int(num_worlds) < 1:
            raise EnvError(f"num_worlds must be a positive integer, got {num_worlds!r}")
        k = cfg.pairs if pairs is None else pairs
        if not isinstance(k, int | np.integer) or not 1 <= int(k) <= 64:
            raise EnvError(f"pairs must be an integer in 1..64, got {k!r}")
        if k != cfg.pairs:
            cfg = dataclasses.replace(cfg, pairs=int(k))
        world_pool, self._env_keys, self._uniform, spawn_candidates = _pool_helpers()
        if worlds is not None:
            pool = list(worlds)
            if not pool or not all(isinstance(w, World) for w in pool):
                raise EnvError("worlds must be a non-empty sequence of World")
            if len({w.shape for w in pool}) != 1:
                raise EnvError("all worlds must have one shape")
            cfg = config_for_world(cfg, pool[0])
            self._procedural = len(pool) > 1
        else:
            try:
                pool = world_pool(cfg)
            except LfscanError as e:
                raise EnvError(f"cannot generate the world pool: {e}") from None
            self._procedural = cfg.procedural and len(pool) > 1
        self.config = cfg
        self.worlds = pool
        self.num_worlds = n = int(num_worlds)
        self.pairs = kk = int(k)
        self.num_envs = n * kk
        self.autoreset = autoreset
        self._tables = make_tables(cfg)
        self._build_pool(pool, spawn_candidates)
        self._alloc()
        self._make_spaces()
        self._seed = seed
        self._seeded = False

    # --- construction -----------------------------------------------------------------------------

    def _build_pool(self, pool: list[World], spawn_candidates) -> None:
        cfg = self.config
        t = self._tables
        w = cfg.window_vox
        h = self._h = w // 2
        x, y, z = self._shape = cfg.world.shape
        xp, yp, zp = self._pshape = (x + 2 * h, y + 2 * h, z + 2 * h)
        self._strides = np.array([yp * zp, zp, 1], dtype=np.int64)
        p = self._psize = xp * yp * zp
        m = len(pool)
        occ = np.stack([wd.occupied for wd in pool]).astype(bool)
        self._pool_occ = occ
        occ_pad = np.ones((m, xp, yp, zp), dtype=np.uint8)
        occ_pad[:, h : h + x, h : h + y, h : h + z] = occ
        outside = np.ones((xp, yp, zp), dtype=bool)
        outside[h : h + x, h : h + y, h : h + z] = False
        self._code = np.where(outside, np.uint8(_OUTSIDE), occ_pad).reshape(-1)
        occ_flat = occ_pad.reshape(-1)
        self._pool_free = np.array([wd.free_count for wd in pool], dtype=np.int64)
        if np.any(self._pool_free == 0):
            raise EnvError("a world has no free voxel")
        s0, s1 = int(self._strides[0]), int(self._strides[1])
        self._corner = h * (s0 + s1 + 1)
        self._span = (w - 1) * (s0 + s1 + 1) + 1
        self._win_occ = np.lib.stride_tricks.as_strided(
            occ_flat, shape=(m * p - self._span + 1, w, w, w), strides=(1, s0, s1, 1), writeable=False
        )
        # Each padded (n, e) column packed into one word (bit u set = occupied / measured): a window is
        # then W x W words, shifted by its lowest u and expanded to bytes through a table of all W-bit
        # patterns (16-byte rows: a fixed-size copy each), much faster than a byte gather of W^2 rows.
        self._bits_dtype = np.uint32 if zp <= 32 else (np.uint64 if zp <= 64 else None)
        self._use_bits = self._bits_dtype is not None and w <= 13
        self._ncol = xp * yp
        if self._use_bits:
            bd = self._bits_dtype
            self._bit_of_u = np.ones(1, dtype=bd) << np.arange(zp, dtype=bd)
            self._pool_bits = (occ_pad.astype(bd) * self._bit_of_u).sum(axis=3, dtype=bd).reshape(-1)
            ii, jj = np.meshgrid(np.arange(w), np.arange(w), indexing="ij")
            self._win_cols = (ii * yp + jj).reshape(-1).astype(np.int64)
            pat = np.arange(1 << w, dtype=np.int64)
            lut = np.zeros((1 << w, 16), dtype=np.uint8)
            lut[:, :w] = (pat[:, None] >> np.arange(w)[None, :]) & 1
            self._lut16 = lut.view(np.dtype((np.void, 16))).reshape(-1)
            self._bits_mask = bd((1 << w) - 1)
        st = self._strides
        self._delta_flat = ACTION_DELTA_VOX @ st
        self._form_flat = t.formation @ st
        self._arc_flat = t.arc_offsets @ st  # (8, 2, Ka)
        self._line_flat = t.line_offsets @ st  # (8, L)
        # Bit b of _beam_ok[world * P + q]: the beam from padded offset q at bearing b is inside and free.
        free2 = occ_pad.reshape(m, p) == 0
        beam_ok = np.zeros((m, p), dtype=np.uint8)
        for b in range(NUM_BEARINGS):
            good = np.ones((m, p), dtype=bool)
            for off in np.unique(self._line_flat[b][t.line_valid[b]]):
                good &= _shifted_free(free2, int(off))
            beam_ok |= good.astype(np.uint8) << np.uint8(b)
        self._beam_ok = beam_ok.reshape(-1)
        lo = t.line_offsets + h
        f = t.formation + h
        self._follower_pos = ((f[:, 0] * w + f[:, 1]) * w + f[:, 2]).astype(np.int64)
        nb = self._nb = coarse_block_count(cfg)
        if nb:
            bidx = np.full((xp, yp, zp), nb, dtype=np.int64)
            blk = coarse_block_index(cfg)
            bidx[h : h + x, h : h + y, h : h + z] = blk
            self._block_flat = bidx.reshape(-1)
            vol = np.bincount(blk.reshape(-1), minlength=nb).astype(np.float64)
            self._block_inv_vol = 1.0 / vol
            self._pool_block_free = np.stack(
                [
                    np.bincount(blk.reshape(-1), weights=(~wd.occupied).reshape(-1), minlength=nb)
                    for wd in pool
                ]
            )
        del lo
        # Spawn candidates per (world, pair): the single env's rule, restricted to the pair's strip.
        kk = self.pairs
        starts = np.zeros((m, kk), dtype=np.int64)
        counts = np.zeros((m, kk), dtype=np.int64)
        cands = []
        total = 0
        for wi, wd in enumerate(pool):
            c = spawn_candidates(wd, cfg.spawn_max_agl_vox, t.formation)
            for pk in range(kk):
                lo_n, hi_n = strip_bounds(x, kk, pk, cfg.separation_vox)
                fn = c[:, 0] + t.formation[c[:, 3], 0]
                sel = c[(c[:, 0] >= lo_n) & (c[:, 0] < hi_n) & (fn >= lo_n) & (fn < hi_n)] if kk > 1 else c
                if len(sel) == 0:
                    raise EnvError(
                        f"a world has no launch point for pair {pk + 1} of {kk} in its north strip "
                        f"{lo_n}..{hi_n - 1}; use fewer pairs or a larger grid"
                    )
                cands.append(sel)
                starts[wi, pk] = total
                counts[wi, pk] = len(sel)
                total += len(sel)
        self._cand = np.concatenate(cands)
        self._cand_start, self._cand_count = starts, counts
        shp = np.asarray(self._shape, dtype=np.float64)
        self._inv_shape = 1.0 / shp
        self._inv_shape_m1 = 1.0 / np.maximum(shp - 1.0, 1.0)
        self._inv_diag = 1.0 / float(np.sqrt((shp * shp).sum()))
        s = cfg.separation_vox
        r = np.arange(-s + 1, s)
        ball = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        self._sep_ball = ball[(ball * ball).sum(axis=1) < s * s]

    def _alloc(self) -> None:
        cfg = self.config
        n, kk, r = self.num_worlds, self.pairs, self.num_envs
        w = cfg.window_vox
        p = self._psize
        self._meas_pad = np.zeros((n, *self._pshape), dtype=bool)
        self._meas_flat = self._meas_pad.reshape(-1)
        s0, s1 = int(self._strides[0]), int(self._strides[1])
        self._win_meas = np.lib.stride_tricks.as_strided(
            self._meas_flat.view(np.uint8),
            shape=(n * p - self._span + 1, w, w, w),
            strides=(1, s0, s1, 1),
            writeable=False,
        )
        self._meas_bits = np.zeros(n * self._ncol, dtype=self._bits_dtype) if self._use_bits else None
        self.row_world = np.repeat(np.arange(n, dtype=np.int64), kk)
        self.row_pair = np.tile(np.arange(kk, dtype=np.int64), n)
        self._rows = np.arange(r, dtype=np.int64)
        self.world_idx = np.zeros(n, dtype=np.int64)
        self.leader_vox = np.zeros((r, 3), dtype=np.int64)
        self.follower_vox = np.zeros((r, 3), dtype=np.int64)
        self.bearing_idx = np.zeros(r, dtype=np.int64)
        self.home_vox = np.zeros((r, 3), dtype=np.int64)
        self.battery_frac = np.ones((r, 2), dtype=np.float32)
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
        self._unmeasured = np.zeros((n, max(self._nb, 1) + 1), dtype=np.float64)
        self._ep_reward = np.zeros(r, dtype=np.float64)
        self._ep_coll = np.zeros(r, dtype=np.int64)
        self._ep_bound = np.zeros(r, dtype=np.int64)
        self._ep_sep = np.zeros(r, dtype=np.int64)
        self._keys = np.zeros(n, dtype=np.uint64)
        self._episode = np.zeros(n, dtype=np.uint64)
        c = len(SWARM_CHANNELS)
        self.obs = {
            "map": np.zeros((r, c, w, w, w), dtype=np.uint8),
            "vec": np.zeros((r, vec_size(cfg)), dtype=np.float32),
        }
        self._map_flat = self.obs["map"].reshape(-1)
        if self._use_bits:
            self._win_dst = np.ndarray(
                shape=(r, 2 * w * w),
                dtype=np.dtype((np.void, 16)),
                buffer=self.obs["map"],
                offset=0,
                strides=(self.obs["map"].strides[0], w),
            )
        self._map_base = np.arange(r, dtype=np.int64) * (c * w**3)
        self.final_obs = {k: np.zeros_like(v) for k, v in self.obs.items()}
        self.final_mask = np.zeros(r, dtype=bool)
        self.reward = np.zeros(r, dtype=np.float32)
        self.terminated = np.zeros(r, dtype=bool)
        self.truncated = np.zeros(r, dtype=bool)
        self._stats: list[dict[str, np.ndarray]] = []
        self._lay = vec_layout(cfg)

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
    def free_count(self) -> np.ndarray:
        """(N,) free voxels of each world row's current world."""
        return self._pool_free[self.world_idx]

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
        occ = self._pool_occ[self.world_idx[self.row_world]]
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
            self._keys[:] = self._env_keys(int(s), self.num_worlds)
            self._episode[:] = 0
            self._seeded = True
        opts = dict(options or {})
        unknown = set(opts) - {"world_idx", "measured", "launch"}
        if unknown:
            raise EnvError(f"unknown reset option(s) {sorted(unknown)}; known: world_idx, measured, launch")
        self._stats.clear()
        self.final_mask[:] = False
        self._reset_worlds(np.arange(self.num_worlds, dtype=np.int64), **opts)
        self._write_obs(self._rows)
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
        a_all = self._check_actions(actions)
        cfg = self.config
        t = self._tables
        kk = self.pairs
        self.acted[:] = self.live
        self.world_ended[:] = False
        rows = self._rows if self.live.all() else np.flatnonzero(self.live)
        a = a_all[rows]
        wrow = self.row_world[rows]
        wbase = self.world_idx[wrow] * self._psize
        lflat = self._lflat[rows]
        bearing = self.bearing_idx[rows]
        code = self._code

        l_new = lflat + self._delta_flat[a]
        pair_code = code[wbase + l_new] << np.uint8(2)
        pair_code |= code[wbase + l_new + self._form_flat[bearing]]
        lc, fc = pair_code >> 2, pair_code & 3
        boundary = (lc == _OUTSIDE).astype(np.int64) + (fc == _OUTSIDE)
        collision = (lc == _OCCUPIED).astype(np.int64) + (fc == _OCCUPIED)
        is_move = a < 6
        move_ok = (pair_code == 0) & is_move
        is_orbit = (a == 6) | (a == 7)
        arc_code = code[(wbase + lflat)[:, None] + self._arc_flat[bearing, (a == 7).astype(np.int64)]]
        arc_occ = (arc_code != 0).any(axis=1)
        arc_out = (arc_code == _OUTSIDE).any(axis=1)
        orbit_ok = is_orbit & ~arc_occ
        boundary += is_orbit & arc_out
        collision += is_orbit & ~arc_out & arc_occ
        is_ret = a == RETURN

        sep_block = np.zeros(len(rows), dtype=bool)
        if kk > 1:
            sep_block = self._separation_blocks(rows, a, move_ok, orbit_ok, is_ret)
            move_ok &= ~sep_block
            orbit_ok &= ~sep_block

        drain = step_drain_frac(t, a, move_ok | orbit_ok, bearing, self._rtl[rows])
        leader = self.leader_vox[rows] + ACTION_DELTA_VOX[a] * move_ok[:, None]
        home = self.home_vox[rows]
        np.copyto(leader, home, where=is_ret[:, None])
        lflat = np.where(move_ok, l_new, lflat)
        if is_ret.any():
            lflat[is_ret] = (home[is_ret] + self._h) @ self._strides
        bearing = (bearing + ACTION_BEARING_STEP[a] * orbit_ok) % NUM_BEARINGS
        self.leader_vox[rows] = leader
        self.follower_vox[rows] = leader + t.formation[bearing]
        self.bearing_idx[rows] = bearing
        self._lflat[rows] = lflat
        battery = self.battery_frac[rows] - drain.astype(np.float32)

        new_vox = self._measure(rows, skip=is_ret)

        rtl = rtl_cost_frac_from_rates(leader, home, t.rates)
        self._rtl[rows] = rtl
        need = rtl + cfg.battery_reserve_frac
        need[is_ret] = 0.0
        n_depleted = (battery < need).sum(axis=1)
        np.maximum(battery, 0.0, out=battery)
        self.battery_frac[rows] = battery
        depleted = n_depleted > 0
        rew = (
            cfg.r_scan * new_vox
            - cfg.r_collision * collision
            - cfg.r_boundary * boundary
            - cfg.r_battery * n_depleted
            - cfg.r_energy * (drain[:, 0] + drain[:, 1])
            + cfg.r_return * (is_ret & ~depleted)
            - cfg.r_separation * sep_block
        )
        self.reward[:] = 0.0
        self.reward[rows] = rew
        steps = self.step_idx[rows] + 1
        self.step_idx[rows] = steps
        term = is_ret | depleted
        self.terminated[:] = False
        self.truncated[:] = False
        self.terminated[rows] = term
        self.truncated[rows] = ~term & (steps >= cfg.max_steps)
        self._ep_reward[rows] += rew
        self._ep_coll[rows] += collision
        self._ep_bound[rows] += boundary
        self._ep_sep[rows] += sep_block

        ended = self.terminated | self.truncated
        self.live &= ~ended
        self._write_obs(rows)
        self.final_mask[:] = ended
        if ended.any():
            er = np.flatnonzero(ended)
            dep = np.zeros(self.num_envs, dtype=bool)
            dep[rows] = depleted
            ret = np.zeros(self.num_envs, dtype=bool)
            ret[rows] = is_ret & ~depleted
            self._record(er, dep[er], ret[er])
            self.final_obs["map"][er] = self.obs["map"][er]
            self.final_obs["vec"][er] = self.obs["vec"][er]
            done_w = ~self.live.reshape(self.num_worlds, kk).any(axis=1) & ~self.world_done
            self.world_done |= done_w
            self.world_ended[:] = done_w
            if self.autoreset and done_w.any():
                wr = np.flatnonzero(done_w)
                more = self.sortie[wr] < cfg.campaign_sorties
                if more.any():
                    self._next_sortie(wr[more])
                if not more.all():
                    self._reset_worlds(wr[~more])
                rr = (wr[:, None] * kk + np.arange(kk)).reshape(-1)
                self._write_obs(rr)
        return self.obs, self.reward, self.terminated, self.truncated

    def pop_episode_stats(self) -> dict[str, np.ndarray]:
        """Metrics of the sorties ended since the last call, one row per pair (SWARM_STAT_KEYS).

        coverage and measured_vox are the pair's world's (all pairs) when the pair's sortie ended.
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

    def _separation_blocks(self, rows, a, move_ok, orbit_ok, is_ret) -> np.ndarray:
        """(len(rows),) bool: the move or orbit would end closer than the separation to another pair."""
        n, kk = self.num_worlds, self.pairs
        t = self._tables
        cur = np.stack([self.leader_vox, self.follower_vox], axis=1)  # (R, 2, 3)
        new_l = self.leader_vox[rows] + ACTION_DELTA_VOX[a] * move_ok[:, None]
        new_b = (self.bearing_idx[rows] + ACTION_BEARING_STEP[a] * orbit_ok) % NUM_BEARINGS
        prop = cur.copy()
        prop[rows] = np.stack([new_l, new_l + t.formation[new_b]], axis=1)
        present = self.live.copy()
        present[rows[is_ret]] = False  # flying home: out of the volume
        # int16 voxel indices (grids are at most 1024 voxels a side): a quarter of the memory traffic.
        prop4 = prop.reshape(n, kk, 2, 3).astype(np.int16)
        both = np.concatenate([cur.reshape(n, kk, 2, 3).astype(np.int16), prop4], axis=2)  # (N, K, 4, 3)
        # (N, K, K', 2, 4): pair k's proposed UAVs against pair k''s current and proposed UAVs.
        d = prop4[:, :, None, :, None, :] - both[:, None, :, None, :, :]
        d = d.astype(np.int32)
        d *= d
        close = (d.sum(axis=-1) < self.config.separation_vox**2).any(axis=(3, 4))
        close &= present.reshape(n, 1, kk) & ~np.eye(kk, dtype=bool)[None]
        blocked = close.any(axis=2).reshape(-1)[rows]
        return blocked & (move_ok | orbit_ok)

    def _measure(self, rows: np.ndarray, skip: np.ndarray | None = None) -> np.ndarray:
        """Mark the clear beams of `rows` measured in their world's map; (len(rows),) new voxels each."""
        b = self.bearing_idx[rows]
        lf = self._lflat[rows]
        wrow = self.row_world[rows]
        clear = ((self._beam_ok[self.world_idx[wrow] * self._psize + lf] >> b.astype(np.uint8)) & 1).astype(
            bool
        )
        if skip is not None:
            clear &= ~skip
        cells = (wrow * self._psize + lf)[:, None] + self._line_flat[b]
        new = self._tables.line_valid[b] & ~self._meas_flat[cells] & clear[:, None]
        hit_row, hit_j = np.nonzero(new)
        hit = cells[hit_row, hit_j]
        if self.pairs > 1 and len(hit):
            # Two pairs of a world measuring one voxel in the same step: it counts once, for the first.
            _, first = np.unique(hit, return_index=True)
            first.sort()
            hit, hit_row = hit[first], hit_row[first]
        self._meas_flat[hit] = True
        if self._use_bits and len(hit):
            zp = self._pshape[2]
            col = hit // zp  # world row * ncol + padded column (the world's block of P is ncol columns)
            np.bitwise_or.at(self._meas_bits, col, self._bit_of_u[hit - col * zp])
        count = np.bincount(hit_row, minlength=len(rows)).astype(np.int64)
        hw = wrow[hit_row]
        self._meas_count += np.bincount(hw, minlength=self.num_worlds)
        if self._nb:
            local = hit - hw * self._psize
            ids = hw * (self._nb + 1) + self._block_flat[local]
            self._unmeasured.reshape(-1)[:] -= np.bincount(ids, minlength=self._unmeasured.size)
        return count

    def _reset_worlds(self, wr: np.ndarray, world_idx=None, measured=None, launch=None) -> None:
        kk = self.pairs
        nw = len(wr)
        keys, ep = self._keys[wr], self._episode[wr]
        draws = np.arange(kk + 1, dtype=np.uint64)
        if world_idx is not None:
            widx = np.asarray(world_idx, dtype=np.int64).reshape(-1)
            if widx.shape != (nw,) or widx.min() < 0 or widx.max() >= len(self.worlds):
                raise EnvError(f"world_idx must be {nw} indices into {len(self.worlds)} worlds")
            u_spawn = self._uniform(keys, ep, draws[1:]) if kk > 1 else self._uniform(keys, ep, 1)[:, None]
        elif self._procedural:
            u = self._uniform(keys, ep, draws)
            widx = np.minimum((u[:, 0] * len(self.worlds)).astype(np.int64), len(self.worlds) - 1)
            u_spawn = u[:, 1:]
        else:
            widx = np.zeros(nw, dtype=np.int64)
            u_spawn = self._uniform(keys, ep, draws[1:]) if kk > 1 else self._uniform(keys, ep, 1)[:, None]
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
        t = self._tables
        self.leader_vox[rows] = c[:, 0:3]
        self.home_vox[rows] = c[:, 0:3]
        self.bearing_idx[rows] = c[:, 3]
        self.follower_vox[rows] = c[:, 0:3] + t.formation[c[:, 3]]
        self._home_bearing[rows] = c[:, 3]
        self._lflat[rows] = (c[:, 0:3] + self._h) @ self._strides
        self.sortie[wr] = 1
        self._start_rows(rows, wr)
        h = self._h
        x, y, z = self._shape
        self._meas_pad[wr] = False
        if measured is not None:
            m = np.asarray(measured, dtype=bool)
            if m.shape != (nw, x, y, z):
                raise EnvError(f"measured must have shape ({nw}, {x}, {y}, {z}), got {m.shape}")
            m = m & ~self._pool_occ[widx]
            self._meas_pad[wr, h : h + x, h : h + y, h : h + z] = m
            self._meas_count[wr] = m.reshape(nw, -1).sum(axis=1)
        else:
            self._meas_count[wr] = 0
        if self._use_bits:
            bits = self._meas_bits.reshape(self.num_worlds, self._ncol)
            if measured is not None:
                bits[wr] = (
                    (self._meas_pad[wr].astype(self._bits_dtype) * self._bit_of_u)
                    .sum(axis=3, dtype=self._bits_dtype)
                    .reshape(nw, -1)
                )
            else:
                bits[wr] = 0
        if self._nb:
            unm = self._pool_block_free[widx].copy()
            if measured is not None:
                blk = self._block_flat.reshape(self._pshape)[h : h + x, h : h + y, h : h + z].reshape(-1)
                for i in range(nw):  # construction-time work of a campaign's sortie start
                    unm[i] -= np.bincount(blk, weights=m[i].reshape(-1), minlength=self._nb)
            self._unmeasured[wr, : self._nb] = unm
            self._unmeasured[wr, self._nb] = 0.0
        self._measure(rows)

    def _next_sortie(self, wr: np.ndarray) -> None:
        """Worlds `wr` begin their next campaign sortie: launch again, fresh batteries, the map kept."""
        kk = self.pairs
        rows = (wr[:, None] * kk + np.arange(kk)).reshape(-1)
        self.sortie[wr] += 1
        self.leader_vox[rows] = self.home_vox[rows]
        self.bearing_idx[rows] = self._home_bearing[rows]
        self.follower_vox[rows] = self.home_vox[rows] + self._tables.formation[self._home_bearing[rows]]
        self._lflat[rows] = (self.home_vox[rows] + self._h) @ self._strides
        self._start_rows(rows, wr)
        self._measure(rows)

    def _start_rows(self, rows: np.ndarray, wr: np.ndarray) -> None:
        """Fresh batteries and episode counters for `rows` (all pairs of the worlds `wr`)."""
        self.battery_frac[rows] = np.asarray(self.config.battery_start_frac, dtype=np.float32)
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
        occ = self._pool_occ[np.repeat(widx, self.pairs)]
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
                "coverage": self._meas_count[wrow] / self._pool_free[self.world_idx[wrow]],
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

    def _write_others(self, rows: np.ndarray) -> None:
        """Rewrite channel 3 (other pairs' UAVs in the window) of `rows`."""
        w = self.config.window_vox
        self.obs["map"][rows, 3] = 0
        sel = np.zeros(self.num_envs, dtype=bool)
        sel[rows] = True
        r, pts = self._others_points(self.live, np.zeros((1, 3), dtype=np.int64))
        rel = pts - self.leader_vox[r] + self._h
        keep = sel[r] & np.all((rel >= 0) & (rel < w), axis=1)
        r, rel = r[keep], rel[keep]
        self._map_flat[self._map_base[r] + 3 * w**3 + (rel[:, 0] * w + rel[:, 1]) * w + rel[:, 2]] = 1

    def _write_obs(self, rows: np.ndarray) -> None:
        """Rewrite the whole observation of `rows` from the current state."""
        if len(rows) == 0:
            return
        w = self.config.window_vox
        wrow = self.row_world[rows]
        start = self._lflat[rows] - self._corner
        m = self.obs["map"]
        if self._use_bits:
            k = len(rows)
            zp = self._pshape[2]
            col = start // zp
            u0 = (start - col * zp).astype(self._bits_dtype)[:, None]
            idx = np.empty((k, 2, w * w), dtype=np.int64)
            for c, (words, base) in enumerate(
                ((self._pool_bits, self.world_idx[wrow] * self._ncol), (self._meas_bits, wrow * self._ncol))
            ):
                g = words[(base + col)[:, None] + self._win_cols]
                np.right_shift(g, u0, out=g)
                np.bitwise_and(g, self._bits_mask, out=idx[:, c])
            rows16 = np.take(self._lut16, idx.reshape(k, -1))
            # Onto 16-byte items at stride W: each row written carries 16 - W zero bytes into the next
            # one, which the copy (in row order) overwrites next; the last row's spill lands in the
            # follower channel, rewritten below.
            if k == self.num_envs:
                np.copyto(self._win_dst, rows16)
            else:
                self._win_dst[rows] = rows16
        else:
            m[rows, 0] = self._win_occ[self.world_idx[wrow] * self._psize + start]
            m[rows, 1] = self._win_meas[wrow * self._psize + start]
        if len(rows) == self.num_envs:
            m[:, 2] = 0
        else:
            m[rows, 2] = 0
        self._map_flat[self._map_base[rows] + 2 * w**3 + self._follower_pos[self.bearing_idx[rows]]] = 1
        if self.pairs > 1:
            self._write_others(rows)
        vec = np.empty((len(rows), self.obs["vec"].shape[1]), dtype=np.float32)
        self._write_vec(vec, rows)
        self.obs["vec"][rows] = vec

    def _write_vec(self, out: np.ndarray, rows: np.ndarray) -> None:
        # The same float operations as BatchedScanEnv._write_vec (float64 math, one rounding to float32).
        lay = self._lay
        wrow = self.row_world[rows]
        leader = self.leader_vox[rows]
        d = self.home_vox[rows] - leader
        out[:, lay["battery"]] = self.battery_frac[rows]
        onehot = lay["bearing_onehot"]
        out[:, onehot] = 0.0
        out[np.arange(len(rows)), onehot.start + self.bearing_idx[rows]] = 1.0
        np.multiply(d, self._inv_shape, out=out[:, lay["home_offset"]])
        np.multiply(np.sqrt(np.einsum("ij,ij->i", d, d)), self._inv_diag, out=out[:, lay["home_dist"].start])
        np.multiply(leader, self._inv_shape_m1, out=out[:, lay["position"]])
        out[:, lay["step_frac"].start] = np.minimum(self.step_idx[rows] * (1.0 / self.config.max_steps), 1.0)
        np.clip(self.battery_frac[rows] - self._rtl[rows], -1.0, 1.0, out=out[:, lay["battery_margin"]])
        np.divide(
            self._meas_count[wrow], self._pool_free[self.world_idx[wrow]], out=out[:, lay["coverage"].start]
        )
        if self._nb:
            np.multiply(
                self._unmeasured[wrow, : self._nb], self._block_inv_vol, out=out[:, lay["coarse_unmeasured"]]
            )


def _shifted_free(free: np.ndarray, off: int) -> np.ndarray:
    """(M, P) bool: out[:, q] = free[:, q + off], False where q + off is outside."""
    p = free.shape[1]
    out = np.zeros_like(free)
    if off >= 0:
        out[:, : p - off] = free[:, off:]
    else:
        out[:, -off:] = free[:, : p + off]
    return out
