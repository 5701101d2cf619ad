"""The world pool of the batched env as one frozen, read-only object of precomputed tables.

Everything the env's step reads that depends only on the config and the pool's worlds lives here,
built once (`WorldPool.build`) and shared by every env with the same config (`pool_for`):

- Padded grids: each world padded by half a window (h = window_vox // 2) on every side, flattened.
  A voxel (n, e, u) of world m is at flat offset `m * padded_size + (n + h, e + h, u + h) @ strides`;
  a move or a window is then an integer offset (`StepTables`), and the padding means "outside".
- Per padded voxel: its code (free, occupied, outside the grid), whether the beam from there is
  clear at each bearing (one bit per bearing), its coarse-map block.
- Per padded (n, e) column, when the column fits in a word: one word with bit u set where occupied
  (`column_bits`), which the window builder (`env/windows.py`) turns into window rows.
- Spawn candidates per world (leader voxel, bearing, follower voxel), the free voxel counts.

A pair axis (several pairs per world) changes nothing here: the tables are per world.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lfscan_cli.env.actions import ACTION_DELTA_VOX, NUM_ACTIONS
from lfscan_cli.env.config import MAX_POOL_VOXELS, EnvConfig, pool_padded_voxels
from lfscan_cli.env.observation import coarse_block_count, coarse_block_index
from lfscan_cli.env.tables import Tables, make_tables
from lfscan_cli.errors import ConfigError, EnvError
from lfscan_cli.world.geometry import NUM_BEARINGS
from lfscan_cli.world.grid import World, generate_world

FREE, OCCUPIED, OUTSIDE = 0, 1, 2
"""Voxel codes of `WorldPool.voxel_code`."""

_WORLD_CACHE: dict[tuple, World] = {}
_WORLD_CACHE_MAX = 4096
_POOL_CACHE: dict[str, WorldPool] = {}
_POOL_CACHE_MAX = 8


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


def pool_for(config: EnvConfig, worlds: list[World] | None = None) -> WorldPool:
    """The WorldPool of `config`'s generated worlds (cached per process), or of the `worlds` given."""
    if worlds is not None:
        return WorldPool.build(config, worlds)
    key = repr(dataclasses.astuple(config))
    hit = _POOL_CACHE.get(key)
    if hit is None:
        if len(_POOL_CACHE) >= _POOL_CACHE_MAX:
            _POOL_CACHE.clear()
        hit = _POOL_CACHE[key] = WorldPool.build(config, world_pool(config))
    return hit


@dataclass(frozen=True, eq=False)
class StepTables:
    """Per-config flat-offset tables of the step (no world data): moves, orbits, beam, follower."""

    delta_flat: np.ndarray
    """(9,) padded flat offset of each action's translation."""
    formation_flat: np.ndarray
    """(8,) flat offset leader -> follower per bearing."""
    move_boundary: np.ndarray
    """(16,) int64 UAVs outside the grid, by the pair's voxel codes (leader << 2 | follower)."""
    move_collision: np.ndarray
    """(16,) int64 UAVs in an occupied voxel, by the same code."""
    move_free: np.ndarray
    """(16,) bool both voxels free, by the same code."""
    move_delta: np.ndarray
    """(9 * 2, 3) int64: row action * 2 + happened, the pair's displacement in voxels."""
    is_move: np.ndarray
    """(9,) bool: the action translates the pair."""
    is_orbit: np.ndarray
    """(9,) bool: the action orbits the follower."""
    orbit_dir: np.ndarray
    """(9,) int64 orbit direction index (clockwise 0, counter-clockwise 1; 0 for the others)."""
    arc_flat: np.ndarray
    """(8, 2, A) follower orbit path offsets per bearing and direction, A in 1, 2, 4, 8 (end repeated):
    "any voxel blocked" is one word compare per pair."""
    line_flat: np.ndarray
    """(8, L) beam voxel offsets per bearing, L in 1, 2, 4, 8 (end repeated, marked invalid)."""
    line_valid: np.ndarray
    """(8, L) bool: which `line_flat` entries are real beam voxels."""
    line_obs: np.ndarray
    """(8, L) offset of each beam voxel in one pair's obs["map"] (measured channel)."""
    follower_obs: np.ndarray
    """(8,) offset of the follower voxel within the follower channel, per bearing."""
    inv_shape: np.ndarray
    """(3,) 1 / grid size per axis (home offset feature)."""
    inv_shape_m1: np.ndarray
    """(3,) 1 / (grid size - 1) per axis (position feature)."""
    inv_diag: float
    """1 / grid diagonal (distance home feature)."""


@dataclass(frozen=True, eq=False)
class WorldPool:
    """Read-only tables of a pool of equally shaped worlds (see the module docstring)."""

    worlds: tuple[World, ...]
    tables: Tables
    """The config's geometry and cost tables (`env/tables.py`)."""
    step: StepTables
    shape: tuple[int, int, int]
    """(X, Y, Z) grid shape."""
    half_window: int
    """h = window_vox // 2, the padding on every side."""
    padded_shape: tuple[int, int, int]
    """(X + 2h, Y + 2h, Z + 2h)."""
    strides: np.ndarray
    """(3,) int64 flat strides of a padded grid."""
    padded_size: int
    """Voxels of one padded grid."""
    window_corner: int
    """Flat offset from a window's min corner to its centre (h, h, h)."""
    occupied: np.ndarray
    """(M, X, Y, Z) bool: the worlds' occupancy."""
    occupied_flat: np.ndarray
    """(M * P,) uint8: padded occupancy (1 = occupied or outside)."""
    voxel_code: np.ndarray
    """(M * P,) uint8: FREE, OCCUPIED or OUTSIDE per padded voxel."""
    beam_clear: np.ndarray
    """(M * P,) uint8: bit b set when the beam from there at bearing b is inside the grid and free."""
    free_count: np.ndarray
    """(M,) int64 free voxels per world."""
    occupied_windows: np.ndarray
    """(M * P - span + 1, W, W, W) strided view: item q is the window with min corner at offset q."""
    column_bits: np.ndarray | None
    """(M * Xp * Yp,) words (uint32 or int64), bit u set where the padded column is occupied; None
    when the bit-word window builder is off (see `env/windows.py`)."""
    block_count: int
    """Coarse-map blocks (0 = off)."""
    block_of_voxel: np.ndarray | None
    """(P,) int64 coarse block per padded voxel (outside: the dummy block `block_count`)."""
    block_inv_volume: np.ndarray | None
    """(block_count,) 1 / voxels per block."""
    block_free: np.ndarray | None
    """(M, block_count) free voxels per block of each world."""
    spawn: np.ndarray
    """(C, 8) int64 per spawn candidate: leader (n, e, u), bearing, follower (n, e, u), leader flat."""
    spawn_start: np.ndarray
    """(M,) first candidate of each world in `spawn`."""
    spawn_count: np.ndarray
    """(M,) candidates of each world."""

    @property
    def size(self) -> int:
        """Worlds in the pool."""
        return len(self.worlds)

    @classmethod
    def build(cls, config: EnvConfig, worlds: list[World]) -> WorldPool:
        """Precompute every table for `worlds` (all of `config.world.shape`)."""
        t = make_tables(config)
        w = config.window_vox
        h = w // 2
        x, y, z = config.world.shape
        xp, yp, zp = x + 2 * h, y + 2 * h, z + 2 * h
        strides = np.array([yp * zp, zp, 1], dtype=np.int64)
        p = xp * yp * zp
        m = len(worlds)
        occupied = np.stack([wd.occupied for wd in worlds]).astype(bool)
        occ_pad = np.ones((m, xp, yp, zp), dtype=np.uint8)
        occ_pad[:, h : h + x, h : h + y, h : h + z] = occupied
        outside = np.ones((xp, yp, zp), dtype=bool)
        outside[h : h + x, h : h + y, h : h + z] = False
        voxel_code = np.where(outside, np.uint8(OUTSIDE), occ_pad.astype(np.uint8)).reshape(-1)
        free_count = np.array([wd.free_count for wd in worlds], dtype=np.int64)
        if np.any(free_count == 0):
            raise EnvError("a world has no free voxel")
        occupied_flat = occ_pad.reshape(-1)
        s0, s1 = int(strides[0]), int(strides[1])
        span = (w - 1) * (s0 + s1 + 1) + 1
        occupied_windows = np.lib.stride_tricks.as_strided(
            occupied_flat, shape=(m * p - span + 1, w, w, w), strides=(1, s0, s1, 1), writeable=False
        )
        bd = bits_dtype_for(config)
        column_bits = None
        if bd is not None:
            weights = np.ones(1, dtype=bd) << np.arange(zp, dtype=bd)
            column_bits = (occ_pad.astype(bd) * weights).sum(axis=3, dtype=bd).reshape(-1)

        nb = coarse_block_count(config)
        block_of_voxel = block_inv_volume = block_free = None
        if nb:
            blk = coarse_block_index(config)
            bidx = np.full((xp, yp, zp), nb, dtype=np.int64)
            bidx[h : h + x, h : h + y, h : h + z] = blk
            block_of_voxel = bidx.reshape(-1)
            vol = np.bincount(blk.reshape(-1), minlength=nb).astype(np.float64)
            block_inv_volume = (1.0 / vol).astype(np.float64)
            block_free = np.stack(
                [
                    np.bincount(blk.reshape(-1), weights=(~wd.occupied).reshape(-1), minlength=nb)
                    for wd in worlds
                ]
            )

        # Spawn candidates per world: leader 0..spawn_max_agl_vox above the column top, follower free.
        cands, starts, counts = [], [], []
        total = 0
        for wd in worlds:
            c = spawn_candidates(wd, config.spawn_max_agl_vox, t.formation)
            if len(c) == 0:
                raise EnvError(
                    "a world has no spawn point (free leader voxel with a free formation position)"
                )
            cands.append(c)
            starts.append(total)
            counts.append(len(c))
            total += len(c)
        cand = np.concatenate(cands)
        leader = cand[:, :3]
        spawn = np.concatenate(
            [cand, leader + t.formation[cand[:, 3]], ((leader + h) @ strides)[:, None]], axis=1
        )

        step = _step_tables(config, t, strides, (x, y, z))
        # Whether the beam is clear depends on the world only: bit b of beam_clear[world * P + q] is
        # set when every beam voxel from padded flat offset q at bearing b is inside the grid and free.
        line = t.line_offsets @ strides
        occ2 = occ_pad.reshape(m, p).astype(bool)
        beam_clear = np.zeros((m, p), dtype=np.uint8)
        for b in range(NUM_BEARINGS):
            good = np.ones((m, p), dtype=bool)
            for off in np.unique(line[b]):
                good &= ~_shifted(occ2, int(off))
            beam_clear |= good.astype(np.uint8) << np.uint8(b)

        pool = cls(
            worlds=tuple(worlds),
            tables=t,
            step=step,
            shape=(x, y, z),
            half_window=h,
            padded_shape=(xp, yp, zp),
            strides=strides,
            padded_size=p,
            window_corner=h * (s0 + s1 + 1),
            occupied=occupied,
            occupied_flat=occupied_flat,
            voxel_code=voxel_code,
            beam_clear=beam_clear.reshape(-1),
            free_count=free_count,
            occupied_windows=occupied_windows,
            column_bits=column_bits,
            block_count=nb,
            block_of_voxel=block_of_voxel,
            block_inv_volume=block_inv_volume,
            block_free=block_free,
            spawn=spawn,
            spawn_start=np.array(starts, dtype=np.int64),
            spawn_count=np.array(counts, dtype=np.int64),
        )
        for f in dataclasses.fields(pool):
            v = getattr(pool, f.name)
            if isinstance(v, np.ndarray) and v.flags.writeable:
                v.setflags(write=False)  # shared between envs: never written after the build
        for f in dataclasses.fields(step):
            v = getattr(step, f.name)
            if isinstance(v, np.ndarray) and v.flags.writeable:
                v.setflags(write=False)
        return pool


def bits_dtype_for(config: EnvConfig) -> type | None:
    """Word type of the padded columns for `config`, or None when the bit-word window builder
    (`env/windows.py`) cannot run."""
    w = config.window_vox
    zp = config.world.size_u_vox + 2 * (w // 2)
    bd = np.uint32 if zp <= 32 else (np.int64 if zp <= 63 else None)
    # w <= 13 keeps the lookup table small; 16 - w <= w^3 is what the 16-byte rows need.
    if bd is None or w > 13 or 16 - w > w**3:
        return None
    return bd


def _step_tables(
    config: EnvConfig, t: Tables, strides: np.ndarray, shape: tuple[int, int, int]
) -> StepTables:
    w = config.window_vox
    h = w // 2
    # Outcome of a move by the pair's two voxel codes (leader << 2 | follower).
    lc, fc = np.arange(16) >> 2, np.arange(16) & 3
    acts = np.arange(NUM_ACTIONS)
    arc = t.arc_offsets @ strides
    arc_len = arc.shape[2]
    # Padded (repeats of the end voxel) to 1, 2, 4 or 8 voxels: "any voxel blocked" is then one word
    # compare per pair instead of a reduction.
    arc_words = next(q for q in (1, 2, 4, 8, arc_len) if q >= arc_len)
    # Beam lines padded the same way (repeats of the end point, marked invalid), so that a pair's row
    # of beam flags is one word: counting them is then a multiply, not a reduction.
    line = t.line_offsets @ strides
    line_len = line.shape[1]
    line_words = next(q for q in (1, 2, 4, 8, line_len) if q >= line_len)
    pad = line_words - line_len
    lo = t.line_offsets + h
    lo = (lo[..., 0] * w + lo[..., 1]) * w + lo[..., 2] + w**3
    f = t.formation + h
    shp = np.asarray(shape, dtype=np.float64)
    return StepTables(
        delta_flat=ACTION_DELTA_VOX @ strides,
        formation_flat=t.formation @ strides,
        move_boundary=((lc == OUTSIDE).astype(np.int64) + (fc == OUTSIDE)).astype(np.int64),
        move_collision=((lc == OCCUPIED).astype(np.int64) + (fc == OCCUPIED)).astype(np.int64),
        move_free=(lc == FREE) & (fc == FREE),
        move_delta=(ACTION_DELTA_VOX[:, None, :] * np.array([0, 1])[None, :, None]).reshape(-1, 3),
        is_move=acts < 6,
        is_orbit=(acts == 6) | (acts == 7),
        orbit_dir=(acts == 7).astype(np.int64),
        arc_flat=np.concatenate([arc, np.repeat(arc[:, :, -1:], arc_words - arc_len, axis=2)], axis=2),
        line_flat=np.concatenate([line, np.repeat(line[:, -1:], pad, axis=1)], axis=1),
        line_valid=np.concatenate([t.line_valid, np.zeros((NUM_BEARINGS, pad), dtype=bool)], axis=1),
        line_obs=np.concatenate([lo, np.repeat(lo[:, -1:], pad, axis=1)], axis=1),
        follower_obs=((f[:, 0] * w + f[:, 1]) * w + f[:, 2]).astype(np.int64),
        inv_shape=1.0 / shp,
        inv_shape_m1=1.0 / np.maximum(shp - 1.0, 1.0),
        inv_diag=1.0 / float(np.sqrt((shp * shp).sum())),
    )


def _shifted(a: np.ndarray, off: int) -> np.ndarray:
    """(M, P) bool `a` shifted along axis 1: out[:, q] = a[:, q + off], True where q + off is outside."""
    p = a.shape[1]
    out = np.ones_like(a)
    if off >= 0:
        out[:, : p - off] = a[:, off:]
    else:
        out[:, -off:] = a[:, : p + off]
    return out


def spawn_candidates(world: World, max_agl_vox: int, formation: np.ndarray) -> np.ndarray:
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
