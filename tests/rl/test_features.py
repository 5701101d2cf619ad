"""Policy-side features: lookahead gains and battery margin in steps."""

from __future__ import annotations

import numpy as np

from lfscan_cli.env import BatchedScanEnv, rtl_cost_frac, valid_action_mask
from lfscan_cli.env.lookahead import new_voxels_after
from lfscan_cli.rl.features import BATTERY_STEPS_SCALE, extra_vec_size, policy_vec, worst_step_cost_frac
from tests.rl.conftest import tiny_env_config


def test_policy_vec_layout_and_values() -> None:
    cfg = tiny_env_config()
    env = BatchedScanEnv(cfg, 6, 0)
    obs = env.reset(seed=0)
    v = policy_vec(obs["vec"], env.state, cfg, True, True)
    f = obs["vec"].shape[1]
    assert v.shape == (6, f + extra_vec_size(True, True)) and v.dtype == np.float32
    np.testing.assert_array_equal(v[:, :f], obs["vec"])
    gains = new_voxels_after(env.state, cfg)
    np.testing.assert_allclose(v[:, f : f + 9], np.where(gains < 0, -1, gains / (cfg.spacing_vox + 1)))
    assert ((v[:, f : f + 9] < 0) == ~valid_action_mask(env.state, cfg)).all()
    # Full battery near home: far more than 20 worst-case steps left -> clipped to 1.
    np.testing.assert_array_equal(v[:, -2:], 1.0)
    # A battery just 5 worst-case steps above the cost home reads 5 / 20.
    worst = worst_step_cost_frac(cfg)
    env.battery_frac[:] = (rtl_cost_frac(env.leader_vox, env.home_vox, cfg) + 5 * worst).astype(np.float32)
    v = policy_vec(obs["vec"], env.state, cfg, True, True)
    np.testing.assert_allclose(v[:, -2:], 5 / BATTERY_STEPS_SCALE, atol=1e-4)
    assert policy_vec(obs["vec"], env.state, cfg, False, False).shape == obs["vec"].shape
