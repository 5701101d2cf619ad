"""The batched leader-follower scan environment and its gymnasium adapters.

Importing this package registers `lfscan/LeaderFollowerScan-v0` with gymnasium.
"""

from lfscan_cli.env.actions import ACTION_NAMES, NUM_ACTIONS
from lfscan_cli.env.batched import EPISODE_STAT_KEYS, BatchedScanEnv, world_pool
from lfscan_cli.env.battery import rtl_cost_frac, step_drain_frac
from lfscan_cli.env.config import ENV_VERSION, EnvConfig, config_for_world, env_config_from_toml
from lfscan_cli.env.gym_env import (
    ENV_ID,
    LeaderFollowerScanEnv,
    LeaderFollowerScanVectorEnv,
    register,
)
from lfscan_cli.env.observation import (
    MAP_CHANNELS,
    build_observation,
    valid_action_mask,
    vec_layout,
    vec_size,
)
from lfscan_cli.env.state import ScanState

register()

__all__ = [
    "ACTION_NAMES",
    "ENV_ID",
    "ENV_VERSION",
    "EPISODE_STAT_KEYS",
    "MAP_CHANNELS",
    "NUM_ACTIONS",
    "BatchedScanEnv",
    "EnvConfig",
    "LeaderFollowerScanEnv",
    "LeaderFollowerScanVectorEnv",
    "ScanState",
    "build_observation",
    "config_for_world",
    "env_config_from_toml",
    "register",
    "rtl_cost_frac",
    "step_drain_frac",
    "valid_action_mask",
    "vec_layout",
    "vec_size",
    "world_pool",
]
