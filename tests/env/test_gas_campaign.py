"""Campaign sorties of the single-pair env with `[gas]`, and the `[env] r_gas_cell` reward (default off)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lfscan_cli.config import from_dict
from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.env import actions as A
from lfscan_cli.errors import ConfigError
from lfscan_cli.gas.config import gas_config_from_dict
from lfscan_cli.gas.envplume import FOUND_PPM_M

STRONG = {
    "observe": True,
    "observe_frame": True,
    "r_gas_log": 1.0,
    "r_gas_found": 7.0,
    "episode": {
        "randomize": True,
        "upwind_frac": [0.0, 0.1],
        "rate_g_s": [5.0, 5.0],
        "speed_mps": [2.0, 2.0],
    },
}


def _config(**env) -> EnvConfig:
    return EnvConfig(max_steps=40, world_pool_size=3, gas=gas_config_from_dict(STRONG), **env)


def _near_the_source(env: BatchedScanEnv) -> None:
    """Every pair a few voxels downwind of its source on the lowest free layer (where it can)."""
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


def _moves(env: BatchedScanEnv, rng) -> np.ndarray:
    """Random valid non-return actions."""
    m = env.action_masks()[:, :8]
    return np.array([rng.choice(np.flatnonzero(r)) for r in m], dtype=np.int64)


def test_a_campaign_sortie_starts_as_the_sequential_harness_places_it() -> None:
    """The env's next sortie after a return == benchmarks/gas_targets.fly_campaign's `next_sortie` call
    (fresh batteries, step 0 at the launch, the map and gas memory carried, the last beam's excess 0, as
    a flight continued with --continue); from then on they are bit for bit the same."""
    camp, one = BatchedScanEnv(_config(campaign_sorties=3), 1, seed=4), BatchedScanEnv(_config(), 1, seed=4)
    camp.reset(), one.reset()
    launch, launch_b = one.leader_vox[0].copy(), int(one.bearing_idx[0])
    _near_the_source(camp), _near_the_source(one)
    rng = np.random.default_rng(1)
    for _ in range(12):
        a = _moves(one, rng)
        camp.step(a), one.step(a)
    assert one._gas_max[0] >= FOUND_PPM_M  # the memory that must carry over is not empty
    measured = one.measured_count.copy()
    o_c, _, term, _ = camp.step(np.array([A.RETURN]))
    assert term[0] and camp.sortie[0] == 2 and camp.pop_episode_stats()["sortie"].tolist() == [1]
    # The harness: the sortie ends on return without stepping; the next one begins at the launch.
    o_1 = one.next_sortie([0])
    assert one.step_idx[0] == 0 and one.leader_vox[0].tolist() == launch.tolist()
    assert int(one.bearing_idx[0]) == launch_b
    last = camp._layout["gas"].start + 3
    assert o_c["vec"][0, last] == 0.0 and o_1["vec"][0, last] == 0.0
    np.testing.assert_array_equal(o_c["vec"], o_1["vec"])
    np.testing.assert_array_equal(o_c["map"], o_1["map"])
    assert camp.measured_count[0] >= measured[0] and camp.measured_count[0] == one.measured_count[0]
    np.testing.assert_array_equal(camp._gas_block_max, one._gas_block_max)
    np.testing.assert_array_equal(camp.leader_vox, one.leader_vox)
    for _ in range(15):
        a = _moves(one, rng)
        o_c, r_c, *_ = camp.step(a)
        o_1, r_1, *_ = one.step(a)
        np.testing.assert_array_equal(o_c["vec"], o_1["vec"])
        np.testing.assert_array_equal(o_c["map"], o_1["map"])
        np.testing.assert_array_equal(r_c, r_1)  # found was paid in sortie 1 in both: not again


def test_after_the_last_sortie_a_fresh_campaign_starts() -> None:
    env = BatchedScanEnv(_config(campaign_sorties=2), 2, seed=9)
    env.reset()
    _near_the_source(env)
    for _ in range(5):
        env.step(_moves(env, np.random.default_rng(0)))
    world, src = env.world_idx.copy(), env._gas_sources.copy()
    env.step(np.array([A.RETURN, A.RETURN]))
    assert env.sortie.tolist() == [2, 2] and env.measured_count.min() > 0
    np.testing.assert_array_equal(env.world_idx, world)
    np.testing.assert_array_equal(env._gas_sources, src)  # the same plume
    env.step(np.array([A.RETURN, A.RETURN]))
    st = env.pop_episode_stats()
    assert st["sortie"].tolist() == [1, 1, 2, 2]
    assert env.sortie.tolist() == [1, 1] and (env._gas_max == 0).all()
    snap = env.snapshot()
    assert "sortie" in snap and "_gas_cells" not in snap


def test_without_a_campaign_or_cells_the_env_and_its_snapshot_are_unchanged() -> None:
    cfg = _config()
    assert (cfg.campaign_sorties, cfg.r_gas_cell) == (1, 0.0)
    env = BatchedScanEnv(cfg, 1, seed=0)
    env.reset()
    snap = env.snapshot()
    assert not {"sortie", "_home_bearing", "_gas_cells"} & set(snap)
    assert "sortie" not in env.pop_episode_stats()
    with pytest.raises(ConfigError, match="r_gas_cell"):
        EnvConfig(r_gas_cell=1.0)
    with pytest.raises(ConfigError, match="r_gas_cel"):
        from_dict(EnvConfig, {"r_gas_cel": 1.0}, where="env")


def _cell(env: BatchedScanEnv, i: int) -> tuple | None:
    """Independent by-hand cell of pair i's leader (None above the paid heights)."""
    x, y, _ = env.pool.shape
    half = np.ceil(0.5 * np.hypot(x, y))
    lv = env.leader_vox[i]
    w = env._gas_wind[i, :2]
    dn, de = lv[0] + 0.5 - x / 2, lv[1] + 0.5 - y / 2
    d = int((dn * w[0] + de * w[1] + half) // env.config.gas_cell_downwind_vox)
    c = int((-dn * w[1] + de * w[0] + half) // env.config.gas_cell_crosswind_vox)
    h = int(lv[2] - env.worlds[env.world_idx[i]].ground_top_vox()[lv[0], lv[1]])
    return (d, c, h) if 0 <= h < env.config.gas_cell_heights_vox else None


def test_gas_cells_pay_once_per_campaign_cell_times_the_crosswind_share() -> None:
    paid = BatchedScanEnv(_config(campaign_sorties=2, r_gas_cell=5.0), 6, seed=3)
    plain = BatchedScanEnv(_config(campaign_sorties=2), 6, seed=3)
    paid.reset(), plain.reset()
    _near_the_source(paid), _near_the_source(plain)
    rng = np.random.default_rng(4)
    seen: list[set] = [set() for _ in range(paid.num_envs)]
    bonuses = repeats = 0
    for t in range(70):
        a = _moves(paid, rng)
        if t == 35:
            a[:] = A.RETURN  # every pair starts its second sortie: the cells stay paid
        _, r1, *_ = paid.step(a)
        _, r0, *_ = plain.step(a)
        for i in range(paid.num_envs):
            key = _cell(paid, i)
            hit = a[i] != A.RETURN and paid._gas_last[i] >= FOUND_PPM_M and key is not None
            expect = 0.0
            if hit and key not in seen[i]:
                seen[i].add(key)
                b = (paid.follower_vox[i] - paid.leader_vox[i])[:2].astype(float)
                w = paid._gas_wind[i, :2]
                expect = 5.0 * abs(b[0] * w[1] - b[1] * w[0]) / np.hypot(*b)
                bonuses += expect > 0
            elif hit:
                repeats += 1
            assert r1[i] - r0[i] == pytest.approx(expect, abs=1e-4), (t, i)
    assert bonuses >= 5 and repeats >= 5
    assert paid._gas_cells.sum() == sum(len(s) for s in seen)


def test_training_envs_with_gas_and_a_campaign_are_the_single_pair_env() -> None:
    from lfscan_cli.env.swarm import SwarmScanEnv
    from lfscan_cli.rl.ppo import TrainConfig, make_envs

    base = TrainConfig()
    base = dataclasses.replace(base, train=dataclasses.replace(base.train, num_envs=2))
    gas = dataclasses.replace(base, env=_config(campaign_sorties=2))
    assert isinstance(make_envs(gas), BatchedScanEnv)
    plain = dataclasses.replace(base, env=dataclasses.replace(gas.env, gas=None))
    assert isinstance(make_envs(plain), SwarmScanEnv)
