"""EnvConfig: everything that shapes the scan environment (world, window, rewards, batteries, spawn).

TOML: `from_dict(EnvConfig, toml["env"])`, where the world parameters are the nested table
`[env.world]`. A run that keeps the world in a top-level `[world]` table (as examples/train.toml
does) loads it with `env_config_from_toml(toml)`, which accepts either layout (not both at once).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from lfscan_cli.errors import EnvError
from lfscan_cli.world.grid import World, WorldConfig

ENV_VERSION = 0
"""Bumped whenever dynamics, rewards or the observation layout change (the `-v0` of the gym id)."""


@dataclass
class EnvConfig:
    """Scan environment parameters; battery costs are fractions of a full battery (1.0)."""

    world: WorldConfig = field(default_factory=WorldConfig)
    """Procedural world parameters (grid size, voxel edge, terrain, obstacles, origin)."""
    window_vox: int = 11
    """Edge of the cubic observation window centred on the leader, voxels (odd)."""
    spacing_vox: int = 3
    """Formation spacing leader -> follower, voxels (at most window_vox // 2)."""
    max_steps: int = 400
    """Steps after which an episode is truncated."""
    procedural: bool = True
    """True: each episode draws a world from the pool; False: one fixed world (pool world 0 or the one given)."""
    world_pool_size: int = 64
    """Number of pre-generated worlds episodes draw from when procedural (resets stay fast)."""
    world_seed: int = 0
    """Pool world k is generate_world(world, world_seed + k); use a different range for held-out worlds."""
    spawn_max_agl_vox: int = 1
    """Leader spawns 0..this many voxels above the top of its column's ground or obstacles."""
    coarse_blocks: tuple[int, int, int] = (4, 4, 2)
    """Coarse global map in `vec`: unmeasured free fraction per block of (n, e, u) blocks; (0, 0, 0) = off."""

    r_scan: float = 1.0
    """Reward per newly measured voxel."""
    r_collision: float = 2.0
    """Penalty per UAV whose move is blocked by terrain or an obstacle."""
    r_boundary: float = 2.0
    """Penalty per UAV whose move would leave the grid."""
    r_battery: float = 20.0
    """Penalty per UAV whose battery can no longer bring it home (ends the episode)."""
    r_energy: float = 20.0
    """Penalty per unit of battery fraction drained (both UAVs summed), incl. the trip home."""
    r_return: float = 0.0
    """Bonus for ending the episode by a safe return to launch (0 = the paper's reward)."""

    battery_start_frac: tuple[float, float] = (1.0, 1.0)
    """Leader and follower battery at spawn, fraction of full."""
    battery_reserve_frac: float = 0.0
    """A UAV is depleted when its battery falls below the cost of flying home plus this reserve."""
    leader_horizontal_frac_per_vox: float = 0.002
    """Leader battery per voxel flown horizontally."""
    leader_climb_frac_per_vox: float = 0.004
    """Leader battery per voxel climbed."""
    leader_descend_frac_per_vox: float = 0.001
    """Leader battery per voxel descended."""
    leader_hover_frac_per_step: float = 0.0005
    """Leader battery per step spent (every action but return)."""
    follower_horizontal_frac_per_vox: float = 0.0025
    """Follower battery per voxel flown horizontally (also per voxel of orbit arc)."""
    follower_climb_frac_per_vox: float = 0.005
    """Follower battery per voxel climbed."""
    follower_descend_frac_per_vox: float = 0.00125
    """Follower battery per voxel descended."""
    follower_hover_frac_per_step: float = 0.0006
    """Follower battery per step spent (every action but return)."""

    def __post_init__(self) -> None:
        if isinstance(self.world, dict):  # convenience for EnvConfig(world={...})
            from lfscan_cli.config import from_dict

            self.world = from_dict(WorldConfig, self.world, where="env.world")
        w = self.window_vox
        if not isinstance(w, int) or w < 3 or w % 2 == 0:
            raise ValueError(f"window_vox must be an odd integer >= 3, got {w!r}")
        if not isinstance(self.spacing_vox, int) or self.spacing_vox < 1:
            raise ValueError(f"spacing_vox must be an integer >= 1, got {self.spacing_vox!r}")
        if self.spacing_vox > w // 2:
            raise ValueError(f"spacing_vox ({self.spacing_vox}) must be at most window_vox // 2 ({w // 2})")
        if min(self.world.shape[:2]) <= self.spacing_vox:
            raise ValueError("the grid must be wider than the formation spacing")
        if self.max_steps < 1:
            raise ValueError("max_steps must be >= 1")
        if self.world_pool_size < 1:
            raise ValueError("world_pool_size must be >= 1")
        if self.world_seed < 0:
            raise ValueError("world_seed must be >= 0")
        if self.spawn_max_agl_vox < 0:
            raise ValueError("spawn_max_agl_vox must be >= 0")
        cb = tuple(self.coarse_blocks)
        if len(cb) != 3 or any(b < 0 for b in cb) or (any(b == 0 for b in cb) and any(b > 0 for b in cb)):
            raise ValueError("coarse_blocks must be three positive block counts, or (0, 0, 0) for off")
        if any(b > s for b, s in zip(cb, self.world.shape, strict=True)):
            raise ValueError("coarse_blocks cannot exceed the grid size on any axis")
        self.coarse_blocks = cb  # type: ignore[assignment]
        lo, fo = self.battery_start_frac
        if not (0.0 < lo <= 1.0 and 0.0 < fo <= 1.0):
            raise ValueError("battery_start_frac values must be in (0, 1]")
        for name in (
            "battery_reserve_frac",
            "leader_horizontal_frac_per_vox",
            "leader_climb_frac_per_vox",
            "leader_descend_frac_per_vox",
            "leader_hover_frac_per_step",
            "follower_horizontal_frac_per_vox",
            "follower_climb_frac_per_vox",
            "follower_descend_frac_per_vox",
            "follower_hover_frac_per_step",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")


def env_config_from_toml(doc: dict[str, Any]) -> EnvConfig:
    """EnvConfig from a parsed TOML document with `[env]` and the world in `[env.world]` or `[world]`."""
    from lfscan_cli.config import from_dict
    from lfscan_cli.errors import ConfigError

    env_table = dict(doc.get("env") or {})
    if "world" in doc:
        if "world" in env_table:
            raise ConfigError("give the world either as [world] or as [env.world], not both")
        env_table["world"] = doc["world"]
    return from_dict(EnvConfig, env_table, where="env")


def config_for_world(cfg: EnvConfig, world: World) -> EnvConfig:
    """`cfg` with its world size, voxel edge and origin replaced by those of a given `world`.

    The env, evaluation on a fixed map and the flight mission all need the config that matches the
    world they run on. Terrain parameters only matter for generation; they are clamped so that the
    replaced config validates. Raises EnvError when the world cannot fit (e.g. fewer than 3 layers).
    """
    x, y, z = world.shape
    wc = cfg.world
    if (wc.size_n_vox, wc.size_e_vox, wc.size_u_vox, wc.voxel_m, wc.origin_lla) == (
        x,
        y,
        z,
        world.voxel_m,
        world.origin_lla,
    ):
        return cfg
    base = min(wc.ground_base_vox, z - 2)
    try:
        new_world = dataclasses.replace(
            wc,
            size_n_vox=x,
            size_e_vox=y,
            size_u_vox=z,
            voxel_m=world.voxel_m,
            ground_base_vox=base,
            clear_top_vox=min(wc.clear_top_vox, z - 1 - base),
            origin_lat_deg=world.origin_lla[0],
            origin_lon_deg=world.origin_lla[1],
            origin_alt_m=world.origin_lla[2],
        )
        return dataclasses.replace(cfg, world=new_world)
    except ValueError as e:
        raise EnvError(f"the given world ({x} x {y} x {z}) does not fit the env config: {e}") from None
