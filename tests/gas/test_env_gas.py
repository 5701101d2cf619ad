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
