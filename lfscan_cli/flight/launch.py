"""Launch and return planning: pure world geometry, no links (testable on a world alone).

- `choose_launch`: where the embedded simulator / SITL put the pair (both columns flyable, level).
- `launch_from_homes`: the start over a running leader's home, the follower's bearing nearest to
  where it stands.
- `return_altitudes_m`: the staggered RTL altitudes above each home, both above every obstacle and
  inside the mission volume (RTL altitudes are flown by the autopilot and bypass the shield, so
  they are bounded here).
- `escape_path`: the shortest path of flyable voxels to open sky (RTL climbs straight up first).

Voxel indices are (north, east, up) of the world grid; NED metres from the world origin.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from lfscan_cli.errors import SafetyError
from lfscan_cli.flight.safety import Shield
from lfscan_cli.world import World, formation_offset_vox


@dataclass
class LaunchPlan:
    """Where the pair starts: the leader's start voxel, the bearing, and both launch columns."""

    leader_vox: np.ndarray
    bearing_idx: int
    follower_vox: np.ndarray


def env_config_for_world(env_config: Any, world: World) -> Any:
    """The policy's EnvConfig with its world size, voxel and origin replaced by `world`'s (EnvError if it cannot fit)."""
    from lfscan_cli.env.config import config_for_world

    return config_for_world(env_config, world)


def choose_launch(
    world: World, spacing_vox: int, seed: int, shield: Shield, start_agl_vox: int = 1
) -> LaunchPlan:
    """A start for the embedded simulator: leader and follower columns `spacing_vox` apart, both flyable.

    The start altitude is `start_agl_vox` above the higher column top; candidates at least two voxels
    inside the grid are preferred; the pick among them is uniform with `seed`.
    """
    top = world.ground_top_vox()
    nx, ny, nz = world.shape
    cands: list[tuple[int, int, int, int]] = []
    for b in range(8):
        dn, de = (int(x) for x in formation_offset_vox(b, spacing_vox))
        for n in range(nx):
            for e in range(ny):
                fn, fe = n + dn, e + de
                if not (0 <= fn < nx and 0 <= fe < ny):
                    continue
                u = max(int(top[n, e]), int(top[fn, fe])) + start_agl_vox
                if u >= nz:
                    continue
                if shield.is_flyable(np.array([n, e, u])) and shield.is_flyable(np.array([fn, fe, u])):
                    cands.append((n, e, u, b))
    if not cands:
        raise SafetyError("the world has no launch spot where both vehicles can take off in formation")
    # Prefer launch columns away from the edges and at similar ground height (not one on a roof).
    offset_by_bearing = {b: tuple(int(x) for x in formation_offset_vox(b, spacing_vox)) for b in range(8)}

    def level(c: tuple[int, int, int, int]) -> bool:
        dn, de = offset_by_bearing[c[3]]
        return abs(int(top[c[0], c[1]]) - int(top[c[0] + dn, c[1] + de])) <= 1

    inner = [c for c in cands if 2 <= c[0] < nx - 2 and 2 <= c[1] < ny - 2]
    pool = [c for c in inner if level(c)] or inner or cands
    n, e, u, b = pool[int(np.random.default_rng(seed).integers(len(pool)))]
    dn, de = offset_by_bearing[b]
    return LaunchPlan(np.array([n, e, u], dtype=np.int64), b, np.array([n + dn, e + de, u], dtype=np.int64))


def launch_from_homes(
    world: World,
    shield: Shield,
    leader_home_ned: np.ndarray,
    follower_home_ned: np.ndarray,
    spacing_vox: int,
    start_agl_vox: int,
) -> LaunchPlan:
    """Start voxel over the leader's home; the follower's bearing closest to where it stands."""
    lh = np.asarray(leader_home_ned, dtype=np.float64)
    fh = np.asarray(follower_home_ned, dtype=np.float64)
    top = world.ground_top_vox()
    lv = world.ned_to_voxel(lh[0], lh[1], lh[2]).astype(np.int64)
    nx, ny, nz = world.shape
    lv[0], lv[1] = np.clip(lv[0], 0, nx - 1), np.clip(lv[1], 0, ny - 1)
    want = math.atan2(fh[1] - lh[1], fh[0] - lh[0])
    order = sorted(range(8), key=lambda b: abs((b * math.pi / 4 - want + math.pi) % (2 * math.pi) - math.pi))
    for b in order:
        dn, de = (int(x) for x in formation_offset_vox(b, spacing_vox))
        fn, fe = lv[0] + dn, lv[1] + de
        if not (0 <= fn < nx and 0 <= fe < ny):
            continue
        u = max(int(top[lv[0], lv[1]]), int(top[fn, fe])) + start_agl_vox
        if (
            u < nz
            and shield.is_flyable(np.array([lv[0], lv[1], u]))
            and shield.is_flyable(np.array([fn, fe, u]))
        ):
            return LaunchPlan(np.array([lv[0], lv[1], u]), b, np.array([fn, fe, u]))
    raise SafetyError("no flyable formation around the leader's home in this world")


def return_altitudes_m(
    world: World, shield: Shield, homes_up_m: list[float], stagger_m: float | None, first_index: int = 0
) -> list[float]:
    """RTL altitude above each home (metres), vehicle i at one stagger above vehicle i-1.

    The lowest is one voxel above the highest obstacle of the world; SafetyError when the highest
    would leave the mission volume (above the shield's top): the autopilot flies RTL itself, so no
    shield check happens on the way home.
    """
    v = world.voxel_m
    top_up_m = float(world.ground_top_vox().max()) * v
    stagger = v if stagger_m is None else float(stagger_m)
    out = []
    # first_index: several pairs share the stagger (pair p's vehicles are 2p-2 and 2p-1).
    for i, home_up_m in enumerate(homes_up_m, start=first_index):
        rtl_up_m = top_up_m + v + i * stagger
        if rtl_up_m > shield.max_up_m + 1e-9:
            raise SafetyError(
                f"return altitudes do not fit in the mission volume: vehicle {i + 1} would return at "
                f"{rtl_up_m:g} m above the world origin, the top is {shield.max_up_m:g} m "
                f"(flight.rtl_stagger_m = {stagger:g}; obstacles reach {top_up_m:g} m)"
            )
        out.append(max(2.0, rtl_up_m - home_up_m))
    return out


def column_clear(world: World, vox: np.ndarray, up_to_u: int, ring_vox: int = 1) -> bool:
    """Whether the columns above voxel `vox` are free from its layer up to `up_to_u` (or the grid top),
    its own and those within `ring_vox` horizontally: RTL climbs straight up, and a vehicle that stopped
    off its voxel's centre or drifts while climbing must not meet an obstacle beside its column."""
    nx, ny, nz = world.shape
    n, e, u = (int(x) for x in vox)
    top = min(up_to_u, nz - 1)
    if u > top:
        return True
    n0, n1 = max(0, n - ring_vox), min(nx, n + ring_vox + 1)
    e0, e1 = max(0, e - ring_vox), min(ny, e + ring_vox + 1)
    return not bool(world.occupied[n0:n1, e0:e1, u : top + 1].any())


def escape_path(
    world: World, shield: Shield, start: np.ndarray, up_to_u: int, max_nodes: int = 4000
) -> list[np.ndarray] | None:
    """Shortest 6-connected path of flyable voxels from `start` to one with a free column up to
    `up_to_u`; [] when `start` already has one (or is outside the grid), None when none is found."""
    start = np.asarray(start, dtype=np.int64)
    if not bool(world.in_grid(start)) or column_clear(world, start, up_to_u):
        return []
    moves = [np.array(d) for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]
    start_key = tuple(start.tolist())
    prev: dict[tuple[int, ...], tuple[int, ...] | None] = {start_key: None}
    queue = deque([start])
    while queue and len(prev) < max_nodes:
        cur = queue.popleft()
        for d in moves:
            nxt = cur + d
            key = tuple(nxt.tolist())
            if key in prev or not shield.is_flyable(nxt):
                continue
            prev[key] = tuple(cur.tolist())
            if column_clear(world, nxt, up_to_u):
                path = [nxt]
                k = prev[key]
                while k is not None and k != start_key:
                    path.append(np.array(k))
                    k = prev[k]
                return path[::-1]
            queue.append(nxt)
    return None
