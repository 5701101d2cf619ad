"""`[gas] observe_frame`, `r_gas_found`, `r_gas_high`: the plume-search features and rewards (default off)."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.errors import ConfigError
from lfscan_cli.gas.config import gas_config_from_dict
from lfscan_cli.gas.envplume import FOUND_PPM_M, frame_features


def _env(num_envs=12, seed=5, **gas):
    table = {"observe": True, "r_gas_log": 1.0, "episode": {"randomize": True, "upwind_frac": [0.0, 0.1]}}
    table.update(gas)
    cfg = EnvConfig(max_steps=40, world_pool_size=3, gas=gas_config_from_dict(table))
    return BatchedScanEnv(cfg, num_envs=num_envs, seed=seed)


def test_frame_features_by_hand():
    shape = (32, 32, 16)
    leader = np.array([[24, 16, 5], [24, 16, 5], [0, 0, 15]])
    ground = np.array([3, 3, 0])
    # Wind towards the north; towards the east; towards the south-west (a corner far downwind).
    down = np.array([[1.0, 0.0], [0.0, 1.0], [-np.sqrt(0.5), -np.sqrt(0.5)]])
    f = frame_features(down, leader, ground, shape)
    # Leader voxel centre 8.5 north and 0.5 east of the centre, half edge 16, 2 voxels above ground.
    np.testing.assert_allclose(f[0], [8.5 / 16, 0.5 / 16, 2 / 16])
    # Wind to the east: 0.5 downwind, and to the right of east (south) is -8.5.
    np.testing.assert_allclose(f[1], [0.5 / 16, -8.5 / 16, 2 / 16])
    # Corner (-15.5, -15.5) under a south-west wind: 21.9 downwind (clipped to 1), on the axis.
    np.testing.assert_allclose(f[2], [1.0, 0.0, 15 / 16], atol=1e-12)


def test_frame_is_off_by_default_and_appends_three_features():
    plain, framed = _env(seed=3), _env(seed=3, observe_frame=True)
    o0, o1 = plain.reset(), framed.reset()
    assert o0["vec"].shape[1] == 74 and o1["vec"].shape[1] == 77
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.integers(0, 8, plain.num_envs)
        o0, r0, *_ = plain.step(a)
        o1, r1, *_ = framed.step(a)
        # The first 74 features and the reward are those of the env without the frame, bit for bit.
        np.testing.assert_array_equal(o1["vec"][:, :74], o0["vec"])
        np.testing.assert_array_equal(r1, r0)
        for i in range(framed.num_envs):
            w = framed.worlds[framed.world_idx[i]]
            ln, le, _ = framed.leader_vox[i]
            ref = frame_features(
                framed._gas_wind[i : i + 1, :2],
                framed.leader_vox[i : i + 1],
                w.ground_top_vox()[ln, le][None],
                w.shape,
            )[0]
            np.testing.assert_allclose(o1["vec"][i, 74:], ref, atol=1e-6)
    assert framed.observation_space.contains({k: v.copy() for k, v in o1.items()})
    with pytest.raises(ConfigError, match="observe_frame"):
        gas_config_from_dict({"observe_frame": True})


def _near_the_source(env):
    """Place every pair just downwind of its source at the lowest free layer (where it can)."""
    from lfscan_cli.errors import EnvError

    for i in range(env.num_envs):
        src, wind = env._gas_sources[i, 0], env._gas_wind[i]
        w = env.worlds[env.world_idx[i]]
        for d in (3, 4, 5, 6):
            n, e = (np.array([src[0], src[1]]) / w.voxel_m + d * wind[:2]).astype(int)
            if not (0 <= n < w.shape[0] and 0 <= e < w.shape[1]):
                continue
            try:
                env.place([i], [[n, e, w.ground_top_vox()[n, e]]], [2])
                break
            except EnvError:
                continue


def test_found_bonus_once_per_episode_and_height_penalty_while_searching():
    kw = {"r_gas_found": 7.0, "r_gas_high": 3.0}
    strong = {
        "episode": {
            "randomize": True,
            "upwind_frac": [0.0, 0.1],
            "rate_g_s": [5.0, 5.0],
            "speed_mps": [2.0, 2.0],
        }
    }
    plain, paid = _env(seed=8, **strong), _env(seed=8, observe_frame=True, **kw, **strong)
    plain.reset(), paid.reset()
    _near_the_source(plain), _near_the_source(paid)
    rng = np.random.default_rng(2)
    found_before = np.zeros(paid.num_envs, dtype=bool)
    bonuses = 0
    for _ in range(80):
        a = rng.integers(0, 8, plain.num_envs)
        _, r0, *_ = plain.step(a)
        o1, r1, *_ = paid.step(a)
        done = paid.final_mask.copy()
        live = ~done  # finished pairs were reset: their state is the next episode's
        gas_max = np.where(done, np.nan, paid._gas_max)
        found_now = gas_max >= FOUND_PPM_M
        agl = o1["vec"][:, 76]
        expect = r0 + 7.0 * (found_now & ~found_before) - 3.0 * agl * ~found_before
        np.testing.assert_allclose(r1[live], expect[live], rtol=1e-6, atol=1e-4)
        bonuses += int((found_now & ~found_before & live).sum())
        found_before = np.where(done, False, found_now)
    assert bonuses >= 2  # some pairs found their plume (and were paid once each)
