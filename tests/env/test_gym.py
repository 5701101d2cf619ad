"""Gymnasium registration, check_env, make_vec(1024), SyncVectorEnv equivalence, SB3 PPO, TOML config."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lfscan_cli.env  # noqa: F401  (registers the env)
from lfscan_cli.config import from_dict
from lfscan_cli.env import ENV_ID, EnvConfig, env_config_from_toml
from lfscan_cli.env.gym_env import LeaderFollowerScanEnv, LeaderFollowerScanVectorEnv
from lfscan_cli.errors import ConfigError, EnvError
from tests.env.conftest import small_config


def test_make_and_check_env() -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    obs2, *_ = env.step(0)
    assert env.observation_space.contains(obs2)
    with pytest.raises(EnvError):
        env.unwrapped.step(9)
    with pytest.raises(EnvError):
        env.unwrapped.step(1.5)
    with pytest.raises(EnvError):
        env.unwrapped.step(np.array([1, 2]))


def test_module_prefixed_id_and_kwargs() -> None:
    env = gym.make("lfscan_cli.env:" + ENV_ID, config={"window_vox": 7, "max_steps": 5})
    obs, _ = env.reset(seed=0)
    assert obs["map"].shape == (3, 7, 7, 7)
    done = False
    steps = 0
    while not done:
        _, _, term, trunc, info = env.step(0)
        done = term or trunc
        steps += 1
    assert steps <= 5 and "coverage" in info
    with pytest.raises(EnvError, match="reset"):
        env.unwrapped.step(0)


def test_make_vec_1024_is_the_batched_env() -> None:
    venv = gym.make_vec(ENV_ID, num_envs=1024, vectorization_mode="vector_entry_point")
    assert isinstance(venv.unwrapped, LeaderFollowerScanVectorEnv) and venv.num_envs == 1024
    obs, _ = venv.reset(seed=0)
    assert obs["map"].shape == (1024, 3, 11, 11, 11) and venv.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    seen_final = False
    for _ in range(5):
        a = rng.integers(0, 9, size=1024)
        obs, rew, term, trunc, infos = venv.step(a)
        assert rew.shape == (1024,) and term.dtype == bool
        if "final_obs" in infos:
            seen_final = True
            rows = np.flatnonzero(infos["_final_obs"])
            assert infos["final_obs"][rows[0]]["map"].shape == (3, 11, 11, 11)
            assert infos["final_info"]["_coverage"][rows].all()
    assert seen_final  # ~11% return actions end episodes every step
    venv.close()


def test_sync_vector_env_of_singles_equals_batched() -> None:
    cfg = small_config(max_steps=15)
    n = 4
    sync = gym.vector.SyncVectorEnv(
        [lambda: LeaderFollowerScanEnv(cfg) for _ in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    batched = LeaderFollowerScanVectorEnv(num_envs=n, config=cfg)
    o1, _ = sync.reset(seed=21)
    o2, _ = batched.reset(seed=21)
    rng = np.random.default_rng(1)
    for _ in range(40):
        for k in ("map", "vec"):
            np.testing.assert_array_equal(o1[k], o2[k])
        a = rng.integers(0, 9, size=n)
        o1, r1, t1, u1, i1 = sync.step(a)
        o2, r2, t2, u2, i2 = batched.step(a)
        np.testing.assert_allclose(r1, r2, rtol=1e-6)
        np.testing.assert_array_equal(t1, t2)
        np.testing.assert_array_equal(u1, u2)
        if "final_obs" in i1:
            np.testing.assert_array_equal(i1["_final_obs"], i2["_final_obs"])


@pytest.mark.slow
def test_stable_baselines3_ppo_runs() -> None:
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    cfg = small_config(max_steps=30)
    venv = make_vec_env(lambda: LeaderFollowerScanEnv(cfg), n_envs=2, seed=0)
    model = PPO(
        "MultiInputPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0
    )
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    obs = venv.reset()
    act, _ = model.predict(obs, deterministic=True)
    assert act.shape == (2,) and ((act >= 0) & (act < 9)).all()


def test_env_config_from_toml_layouts() -> None:
    doc = {"world": {"size_n_vox": 20, "voxel_m": 2.0}, "env": {"window_vox": 9, "coarse_blocks": [2, 2, 1]}}
    cfg = env_config_from_toml(doc)
    assert cfg.world.size_n_vox == 20 and cfg.world.voxel_m == 2.0 and cfg.window_vox == 9
    assert cfg.coarse_blocks == (2, 2, 1)
    nested = from_dict(EnvConfig, {"world": {"size_n_vox": 20}, "spacing_vox": 2}, where="env")
    assert nested.world.size_n_vox == 20 and nested.spacing_vox == 2
    with pytest.raises(ConfigError, match="not both"):
        env_config_from_toml({"world": {}, "env": {"world": {}}})
    with pytest.raises(ConfigError, match="unknown"):
        env_config_from_toml({"env": {"no_such_key": 1}})
    with pytest.raises(ConfigError, match="window_vox"):
        env_config_from_toml({"env": {"window_vox": 8}})


def test_example_train_toml_loads() -> None:
    from lfscan_cli.config import load_toml
    from tests.conftest import REPO_ROOT

    cfg = env_config_from_toml(load_toml(REPO_ROOT / "examples" / "train.toml"))
    assert cfg.world.shape == (32, 32, 16) and cfg.window_vox == 11


def test_env_config_round_trips_through_dict() -> None:
    from lfscan_cli.config import to_dict

    cfg = EnvConfig(window_vox=9, coarse_blocks=(2, 2, 1), battery_start_frac=(0.9, 0.8))
    back = from_dict(EnvConfig, to_dict(cfg), where="env")
    assert back == cfg
