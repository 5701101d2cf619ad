"""Tiny worlds and training configs that keep the RL tests fast."""

from __future__ import annotations

from lfscan_cli.env import EnvConfig
from lfscan_cli.rl.network import NetworkConfig
from lfscan_cli.rl.ppo import PPOConfig, TrainConfig, TrainSettings
from lfscan_cli.world import WorldConfig


def tiny_env_config(**kw) -> EnvConfig:
    world = WorldConfig(
        size_n_vox=10,
        size_e_vox=10,
        size_u_vox=6,
        hill_height_vox=1.0,
        tree_density=0.02,
        building_density=0.0,
        clear_top_vox=2,
    )
    base = dict(
        world=world,
        window_vox=5,
        spacing_vox=2,
        max_steps=40,
        world_pool_size=8,
        coarse_blocks=(2, 2, 1),
    )
    base.update(kw)
    return EnvConfig(**base)


def tiny_train_config(env_steps: int = 2048, **ppo) -> TrainConfig:
    return TrainConfig(
        env=tiny_env_config(),
        ppo=PPOConfig(rollout_steps=32, minibatches=4, update_epochs=2, **ppo),
        network=NetworkConfig(depth=2, hidden=32, conv_channels=(4, 8)),
        train=TrainSettings(env_steps=env_steps, num_envs=16, seed=1, checkpoint_every_s=0.0),
    )
