"""Small env configs and hand-made worlds for the env tests."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env.config import EnvConfig
from lfscan_cli.world.grid import World, WorldConfig


def small_config(**kw) -> EnvConfig:
    world = WorldConfig(size_n_vox=16, size_e_vox=16, size_u_vox=10, hill_height_vox=3.0, clear_top_vox=2)
    base = dict(
        world=world, window_vox=7, spacing_vox=3, max_steps=40, world_pool_size=4, coarse_blocks=(2, 2, 2)
    )
    base.update(kw)
    return EnvConfig(**base)


def flat_world(shape=(12, 12, 6)) -> World:
    occ = np.zeros(shape, dtype=bool)
    occ[:, :, 0] = True  # ground layer only
    return World(occupied=occ, voxel_m=4.0)


@pytest.fixture
def flat_env():
    from lfscan_cli.env.batched import BatchedScanEnv

    cfg = small_config(max_steps=50)
    env = BatchedScanEnv(cfg, num_envs=1, seed=0, world=flat_world())
    env.reset(seed=0)
    return env
