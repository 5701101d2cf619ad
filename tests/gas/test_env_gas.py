"""`[gas]` in a training config: the env reads the plume each step (beam value, episode sum, reward)."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.gas.beams import BeamSimulator
from lfscan_cli.gas.plume import Plume


def test_env_carries_the_plume_and_rewards_it(tmp_path):
    from lfscan_cli.rl.run import config_to_dict, train_config_from_dict

    doc = {
        "env": {"max_steps": 30, "world_pool_size": 2},
        "gas": {
            "r_gas_per_ppm_m": 0.5,
            "sources": [{"north_m": 40.0, "east_m": 40.0, "height_m": 6.0, "rate_g_s": 5.0}],
            "wind": {"speed_mps": 2.0, "from_deg": 225.0, "stability": "C"},
        },
    }
    cfg = train_config_from_dict(doc)
    assert cfg.env.gas is not None and cfg.env.gas.r_gas_per_ppm_m == 0.5
    assert train_config_from_dict(config_to_dict(cfg)).env == cfg.env  # config.json round trip
    plain = BatchedScanEnv(EnvConfig(max_steps=30, world_pool_size=2), num_envs=16, seed=3)
    env = BatchedScanEnv(cfg.env, num_envs=16, seed=3)
    plain.reset()
    env.reset()
    rng = np.random.default_rng(0)
    seen = 0.0
    for _ in range(30):
        a = rng.integers(0, 8, 16)
        _, r0, *_ = plain.step(a)
        widx = env.world_idx.copy()
        _, r1, *_ = env.step(a)
        lv, fv = env.leader_vox.copy(), env.follower_vox.copy()
        ok = np.isfinite(env.beam_ppm_m)
        # The reading is the exact beam of the kernel used in flight, background included ...
        for i in np.flatnonzero(ok & ~env.final_mask)[:3]:  # finished pairs were reset after their beam
            w = env.worlds[widx[i]]
            sim = BeamSimulator(Plume(cfg.env.gas, w), None)
            ref = sim.true_ppm_m(
                None, (env.leader_vox[i] + 0.5) * w.voxel_m, (env.follower_vox[i] + 0.5) * w.voxel_m
            )[0]
            assert env.beam_ppm_m[i] == pytest.approx(ref, rel=1e-3, abs=1e-2)
        # ... and the reward is the coverage reward plus r_gas times the excess.
        excess = np.where(ok, env.beam_ppm_m - 1.9 * 4.0 * np.linalg.norm(fv - lv, axis=1), 0.0)
        live = ~env.final_mask
        np.testing.assert_allclose(r1[live], (r0 + 0.5 * excess)[live], rtol=1e-4, atol=1e-3)
        seen += excess.sum()
    assert seen > 1.0  # some beams crossed the plume
    stats = env.pop_episode_stats()
    assert "gas_excess_ppm_m" in stats and stats["gas_excess_ppm_m"].sum() > 0
    assert "gas_excess_ppm_m" not in plain.pop_episode_stats()


def _episode_env(num_envs=6, seed=5, **gas):
    from lfscan_cli.gas.config import gas_config_from_dict

    table = {"observe": True, "r_gas_log": 1.0, "episode": {"randomize": True, "upwind_frac": [0.0, 0.1]}}
    table.update(gas)
    cfg = EnvConfig(max_steps=40, world_pool_size=3, gas=gas_config_from_dict(table))
    return BatchedScanEnv(cfg, num_envs=num_envs, seed=seed)


def test_episode_plumes_are_drawn_per_reset_and_match_the_flight_kernel():
    from lfscan_cli.gas.envplume import excess_feature

    env = _episode_env()
    obs = env.reset()
    n = env.num_envs
    configs = [env.gas_episode_config(i) for i in range(n)]
    worlds = [env.worlds[env.world_idx[i]] for i in range(n)]
    winds = {(c.wind.from_deg, c.wind.stability) for c in configs}
    assert len(winds) == n  # every pair its own plume
    for c in configs:
        ep = c.sources[0]
        assert 0.1 <= ep.rate_g_s <= 5.0 and 2.0 <= c.wind.speed_mps <= 8.0 and c.wind.stability in "CDE"
    rng = np.random.default_rng(1)
    best = np.zeros(n)
    blocks = np.zeros((n, 16))
    resets, seen = 0, 0.0
    for _ in range(120):
        obs, *_ = env.step(rng.integers(0, 8, n))
        for i in range(n):
            if env.final_mask[i]:  # a new episode: a new plume, a clean memory
                resets += 1
                configs[i], worlds[i] = env.gas_episode_config(i), env.worlds[env.world_idx[i]]
                best[i], blocks[i] = 0.0, 0.0
                assert obs["vec"][i, -21 + 3 :].max() == 0.0
                continue
            ex = 0.0
            if np.isfinite(env.beam_ppm_m[i]):
                a, b = (env.leader_vox[i] + 0.5) * 4.0, (env.follower_vox[i] + 0.5) * 4.0
                length = np.linalg.norm(b - a)
                ref = BeamSimulator(Plume(configs[i], worlds[i]), None).true_ppm_m(None, a, b)[0]
                assert env.beam_ppm_m[i] == pytest.approx(ref, rel=1e-3, abs=1e-2)
                ex = ref - 1.9 * length
                k = (env.leader_vox[i, 0] // 8) * 4 + env.leader_vox[i, 1] // 8
                blocks[i, k] = max(blocks[i, k], ex)
            best[i] = max(best[i], ex)
            seen = max(seen, ex)
            v = obs["vec"][i, -21:]
            wn, we = (
                -np.cos(np.radians(configs[i].wind.from_deg)),
                -np.sin(np.radians(configs[i].wind.from_deg)),
            )
            np.testing.assert_allclose(v[:3], [wn, we, configs[i].wind.speed_mps / 10], atol=1e-6)
            np.testing.assert_allclose(v[3:5], excess_feature([ex, best[i]]), atol=1e-4)
            np.testing.assert_allclose(v[5:], excess_feature(blocks[i]), atol=1e-4)
    assert resets > 0 and seen > 5.0  # episodes ended and some beam crossed a plume
    assert env.observation_space.contains({k: v.copy() for k, v in obs.items()})


def test_episode_plumes_follow_the_seed_and_snapshot():
    a, b, single = _episode_env(seed=9), _episode_env(seed=9), _episode_env(num_envs=1, seed=11)
    a.reset(), b.reset(), single.reset()
    np.testing.assert_array_equal(a._gas_sources, b._gas_sources)
    np.testing.assert_array_equal(a._gas_sources[2], single._gas_sources[0])  # pair i = env seeded s + i
    c = _episode_env(seed=10)
    c.reset()
    assert not np.array_equal(a._gas_sources, c._gas_sources)
    rng = np.random.default_rng(0)
    for _ in range(10):
        a.step(rng.integers(0, 8, a.num_envs))
    snap = a.snapshot()
    assert "_gas_block_max" in snap and "_gas_sources" in snap
    acts = rng.integers(0, 8, (50, a.num_envs))
    first = [a.step(x)[0]["vec"].copy() for x in acts]
    a.restore(snap)
    again = [a.step(x)[0]["vec"].copy() for x in acts]
    np.testing.assert_array_equal(np.array(first), np.array(again))


def test_gas_observation_is_off_by_default():
    from lfscan_cli.env.observation import vec_size
    from lfscan_cli.gas.config import GasConfig

    plain = EnvConfig(world_pool_size=2)
    quiet = EnvConfig(world_pool_size=2, gas=GasConfig())  # a plume, but not observed
    assert vec_size(plain) == vec_size(quiet) == 53
    assert "_gas_sources" not in BatchedScanEnv(plain, num_envs=1, seed=0).snapshot()


def test_shipped_plume_policy_loads_and_acts_on_the_gas_env():
    import dataclasses
    from pathlib import Path

    from lfscan_cli.rl.policy import load_policy

    pol = load_policy(Path(__file__).resolve().parents[2] / "policies" / "plume")
    cfg = pol.env_config
    assert cfg.gas is not None and cfg.gas.observe and cfg.gas.episode.randomize
    env = BatchedScanEnv(dataclasses.replace(cfg, world_pool_size=2), num_envs=2, seed=0)
    obs = env.reset()
    assert obs["vec"].shape == (2, 74)
    for _ in range(5):
        a = pol.act(obs, env.state)
        assert a.shape == (2,) and (a >= 0).all() and (a < 9).all()
        obs, *_ = env.step(a)
