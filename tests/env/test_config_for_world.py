"""config_for_world: the env config that matches a given world (shared by env, eval and flight)."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import EnvConfig, config_for_world
from lfscan_cli.errors import EnvError
from lfscan_cli.world.grid import World, WorldConfig, generate_world


def test_same_world_keeps_the_config() -> None:
    cfg = EnvConfig()
    w = generate_world(cfg.world, 3)
    assert config_for_world(cfg, w) is cfg


def test_other_size_voxel_and_origin_are_taken_from_the_world() -> None:
    cfg = EnvConfig()
    w = generate_world(WorldConfig(size_n_vox=20, size_e_vox=24, size_u_vox=6, voxel_m=2.5), 1)
    w = World(w.occupied, w.voxel_m, origin_lla=(10.0, 20.0, 30.0))
    new = config_for_world(cfg, w)
    assert new.world.shape == (20, 24, 6) and new.world.voxel_m == 2.5
    assert new.world.origin_lla == (10.0, 20.0, 30.0)
    assert new.world.ground_base_vox + new.world.clear_top_vox < 6  # clamped so it validates
    assert new.window_vox == cfg.window_vox and cfg.world.shape == (32, 32, 16)  # cfg untouched


def test_a_world_too_thin_for_the_config_is_an_env_error() -> None:
    w = World(np.zeros((8, 8, 2), bool), 4.0)
    with pytest.raises(EnvError, match="does not fit"):
        config_for_world(EnvConfig(), w)
