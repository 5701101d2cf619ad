"""EnvConfig: everything that shapes the scan environment (world, window, rewards, batteries, spawn).

TOML: `from_dict(EnvConfig, toml["env"])`, where the world parameters are the nested table
`[env.world]`. A run that keeps the world in a top-level `[world]` table (as examples/train.toml
does) loads it with `env_config_from_toml(toml)`, which accepts either layout (not both at once).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.errors import EnvError
from lfscan_cli.gas.config import GasConfig
from lfscan_cli.world.grid import World, WorldConfig

ENV_VERSION = 0
"""Bumped whenever dynamics, rewards or the observation layout change (the `-v0` of the gym id)."""
EVAL_WORLD_SEED = 1_000_000_000
"""First world seed of the held-out evaluation worlds (training pools must stay below it)."""
MAX_WINDOW_VOX = 31
"""Largest observation window edge, voxels (3 x 31^3 bytes of map per pair)."""
MAX_REWARD = 1e6
"""Largest reward or penalty weight (larger ones only overflow the value function)."""
MAX_POOL_VOXELS = 1 << 27
"""Largest world pool, padded voxels summed over its worlds (about 5 bytes each: ~700 MB)."""


@dataclass
class EnvConfig:
    """Scan environment parameters; battery costs are fractions of a full battery (1.0)."""

    TABLE: ClassVar[str] = "env"

    world: WorldConfig = field(default_factory=WorldConfig)
    """Procedural world parameters (grid size, voxel edge, terrain, obstacles, origin)."""
    window_vox: int = setting(11, ge=3, le=MAX_WINDOW_VOX)
    """Edge of the cubic observation window centred on the leader, voxels (odd)."""
    spacing_vox: int = setting(3, ge=1, le=MAX_WINDOW_VOX // 2)
    """Formation spacing leader -> follower, voxels (at most window_vox // 2)."""
    max_steps: int = setting(400, ge=1, le=1_000_000)
    """Steps after which an episode is truncated."""
    procedural: bool = True
    """True: each episode draws a world from the pool; False: one fixed world (pool world 0 or the one given)."""
    world_pool_size: int = setting(64, ge=1, le=65_536)
    """Number of pre-generated worlds episodes draw from when procedural (resets stay fast)."""
    world_seed: int = setting(0, ge=0, le=2**62)
    """Pool world k is generate_world(world, world_seed + k); use a different range for held-out worlds."""
    spawn_max_agl_vox: int = setting(1, ge=0, le=1024)
    """Leader spawns 0..this many voxels above the top of its column's ground or obstacles."""
    coarse_blocks: tuple[int, int, int] = setting((4, 4, 2), ge=0, le=1024)
    """Coarse global map in `vec`: unmeasured free fraction per block of (n, e, u) blocks; (0, 0, 0) = off."""

    r_scan: float = setting(1.0, ge=0.0, le=MAX_REWARD)
    """Reward per newly measured voxel."""
    r_collision: float = setting(2.0, ge=0.0, le=MAX_REWARD)
    """Penalty per UAV whose move is blocked by terrain or an obstacle."""
    r_boundary: float = setting(2.0, ge=0.0, le=MAX_REWARD)
    """Penalty per UAV whose move would leave the grid."""
    r_battery: float = setting(20.0, ge=0.0, le=MAX_REWARD)
    """Penalty per UAV whose battery can no longer bring it home (ends the episode)."""
    r_energy: float = setting(20.0, ge=0.0, le=MAX_REWARD)
    """Penalty per unit of battery fraction drained (both UAVs summed), incl. the trip home."""
    r_return: float = setting(0.0, ge=0.0, le=MAX_REWARD)
    """Bonus for ending the episode by a safe return to launch (0 = the paper's reward)."""
    gas: GasConfig | None = None
    """A methane plume the beam reads (`[gas]` of a training config: lfscan_cli/gas); None = no gas."""

    battery_start_frac: tuple[float, float] = setting((1.0, 1.0), gt=0.0, le=1.0)
    """Leader and follower battery at spawn, fraction of full."""
    battery_reserve_frac: float = setting(0.0, ge=0.0, le=1.0)
    """A UAV is depleted when its battery falls below the cost of flying home plus this reserve."""
    leader_horizontal_frac_per_vox: float = setting(0.002, ge=0.0, le=1.0)
    """Leader battery per voxel flown horizontally."""
    leader_climb_frac_per_vox: float = setting(0.004, ge=0.0, le=1.0)
    """Leader battery per voxel climbed."""
    leader_descend_frac_per_vox: float = setting(0.001, ge=0.0, le=1.0)
    """Leader battery per voxel descended."""
    leader_hover_frac_per_step: float = setting(0.0005, ge=0.0, le=1.0)
    """Leader battery per step spent (every action but return)."""
    follower_horizontal_frac_per_vox: float = setting(0.0025, ge=0.0, le=1.0)
    """Follower battery per voxel flown horizontally (also per voxel of orbit arc)."""
    follower_climb_frac_per_vox: float = setting(0.005, ge=0.0, le=1.0)
    """Follower battery per voxel climbed."""
    follower_descend_frac_per_vox: float = setting(0.00125, ge=0.0, le=1.0)
    """Follower battery per voxel descended."""
    follower_hover_frac_per_step: float = setting(0.0006, ge=0.0, le=1.0)
    """Follower battery per step spent (every action but return)."""

    pairs: int = setting(1, ge=1, le=64)
    """Leader-follower pairs sharing one world and its measured map (SwarmScanEnv; 1 = one pair)."""
    separation_vox: int = setting(2, ge=1, le=64)
    """Least distance between UAVs of different pairs, voxels (Euclidean between voxel indices)."""
    r_separation: float = setting(2.0, ge=0.0, le=MAX_REWARD)
    """Penalty per pair whose move is blocked because it would come closer than the separation."""
    campaign_sorties: int = setting(1, ge=1, le=64)
    """Sorties per world at auto-reset, the measured map carried over (SwarmScanEnv; 1 = fresh map each)."""

    r_gas_cell: float = setting(0.0, ge=0.0, le=MAX_REWARD)
    """[gas] bonus per new campaign cell (downwind, crosswind, height) with a beam >= 5 ppm*m, x crosswind share."""
    gas_cell_downwind_vox: int = setting(2, ge=1, le=1024)
    """Downwind edge of an r_gas_cell cell in the wind's frame, voxels."""
    gas_cell_crosswind_vox: int = setting(1, ge=1, le=1024)
    """Crosswind edge of an r_gas_cell cell in the wind's frame, voxels."""
    gas_cell_heights_vox: int = setting(4, ge=1, le=1024)
    """Leader heights above its column's ground (0 = the lowest free voxel) whose cells r_gas_cell pays."""

    def __post_init__(self) -> None:
        check(self)
        w = self.window_vox
        if w % 2 == 0:
            raise invalid(self, "window_vox", f"must be an odd integer >= 3, got {w}")
        if self.spacing_vox > w // 2:
            raise invalid(
                self, "spacing_vox", f"({self.spacing_vox}) must be at most window_vox // 2 ({w // 2})"
            )
        if min(self.world.shape[:2]) <= self.spacing_vox:
            raise invalid(self, "spacing_vox", f"({self.spacing_vox}) must be less than the grid's width")
        if self.r_gas_cell and self.gas is None:
            raise invalid(self, "r_gas_cell", "needs a [gas] plume (the cells are where beams read it)")
        cb = self.coarse_blocks
        if any(b == 0 for b in cb) and any(b > 0 for b in cb):
            raise invalid(
                self, "coarse_blocks", f"must be three positive block counts or [0, 0, 0], got {list(cb)}"
            )
        if any(b > s for b, s in zip(cb, self.world.shape, strict=True)):
            raise invalid(
                self,
                "coarse_blocks",
                f"{list(cb)} cannot exceed the grid size {list(self.world.shape)} on any axis",
            )


def pool_padded_voxels(config: EnvConfig) -> int:
    """Padded voxels of one pool world (the grid plus half a window on every side)."""
    h = config.window_vox // 2
    wc = config.world
    return (wc.size_n_vox + 2 * h) * (wc.size_e_vox + 2 * h) * (wc.size_u_vox + 2 * h)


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
