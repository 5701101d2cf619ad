"""SwarmScanEnv for training: snapshot/restore is exact, the active mask, campaign starts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lfscan_cli.env import actions as A
from lfscan_cli.env.batched import BatchedScanEnv
from lfscan_cli.env.observation import coarse_block_count, coarse_block_index, vec_layout
from lfscan_cli.env.swarm import SwarmScanEnv
from lfscan_cli.errors import EnvError
from tests.env.conftest import small_config


def _actions(rng, r, p_return=0.05):
    a = rng.integers(0, 8, size=r)
    a[rng.random(r) < p_return] = A.RETURN
    return a


def _run(env: SwarmScanEnv, acts: np.ndarray) -> list:
    out = []
    for a in acts:
        obs, rew, term, trunc = env.step(a)
        out.append(
            (obs["map"].copy(), obs["vec"].copy(), rew.copy(), term.copy(), trunc.copy(), env.acted.copy())
        )
        out.append(env.pop_episode_stats())
    return out


def _assert_same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        if isinstance(x, dict):
            assert x.keys() == y.keys()
            for k in x:
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"item {i} stat {k}")
        else:
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v, err_msg=f"item {i}")


def test_a_step_after_restore_is_bit_identical() -> None:
    cfg = small_config(max_steps=12, separation_vox=3, campaign_sorties=2)
    env = SwarmScanEnv(cfg, 4, 3, seed=11)
    env.reset()
    rng = np.random.default_rng(0)
    for a in [_actions(rng, env.num_envs) for _ in range(17)]:
        env.step(a)
    env.pop_episode_stats()
    snap = env.snapshot()
    acts = np.stack([_actions(rng, env.num_envs) for _ in range(60)])  # resets and sorties inside
    first = _run(env, acts)
    assert sum(len(s["env_idx"]) for s in first[1::2]) > env.num_envs  # episodes ended in there
    env.restore(snap)
    _assert_same(first, _run(env, acts))
    # Into another env of the same shape that has lived differently (other seed, other steps).
    other = SwarmScanEnv(cfg, 4, 3, seed=99)
    other.reset()
    for a in [_actions(rng, env.num_envs) for _ in range(5)]:
        other.step(a)
    other.restore(snap)
    _assert_same(first, _run(other, acts))


def test_restore_refuses_a_snapshot_of_another_env() -> None:
    cfg = small_config(max_steps=12)
    env = SwarmScanEnv(cfg, 2, 2, seed=0)
    env.reset()
    snap = env.snapshot()
    with pytest.raises(EnvError, match="lacks leader_vox"):
        env.restore({k: v for k, v in snap.items() if k != "leader_vox"})
    with pytest.raises(EnvError, match="world_idx is int64 \\(2,\\), this env needs int64 \\(4,\\)"):
        SwarmScanEnv(cfg, 4, 2, seed=0).restore(snap)


def test_active_mask_idle_pairs_and_world_ended() -> None:
    cfg = small_config(max_steps=10)
    env = SwarmScanEnv(cfg, 2, 2, seed=3)
    env.reset()
    assert env.active.shape == (2, 2) and env.active.all()
    a = np.full(4, A.ORBIT_CW)
    a[0] = A.RETURN
    env.step(a)
    assert env.active.tolist() == [[False, True], [True, True]]
    assert not env.world_ended.any()
    before_map, before_vec = env.obs["map"][0].copy(), env.obs["vec"][0].copy()
    mask = env.active.copy()
    _, rew, term, trunc = env.step(np.full(4, A.NORTH))
    np.testing.assert_array_equal(env.acted, mask.reshape(-1))
    assert rew[0] == 0.0 and not term[0] and not trunc[0] and not env.final_mask[0]
    np.testing.assert_array_equal(env.obs["map"][0], before_map)
    np.testing.assert_array_equal(env.obs["vec"][0], before_vec)
    # Pair 2 of world 1 returns: world 1 is done, resets in the same step, all active again.
    a = np.full(4, A.ORBIT_CW)
    a[1] = A.RETURN
    _, _, term, _ = env.step(a)
    assert term[1] and env.world_ended.tolist() == [True, False]
    assert env.active.all() and env.step_idx[0] == 0 and env.step_idx[1] == 0
    with pytest.raises(ValueError):
        env.active[0, 0] = False  # a read-only view


def _coarse_from_map(env: SwarmScanEnv, w: int) -> np.ndarray:
    """The coarse unmeasured fractions of world w, straight from its measured map (slow, obvious)."""
    blk = coarse_block_index(env.config).reshape(-1)
    nb = coarse_block_count(env.config)
    free = ~env.worlds[env.world_idx[w]].occupied.reshape(-1)
    unmeasured = free & ~env.measured()[w].reshape(-1)
    vol = np.bincount(blk, minlength=nb)
    return (np.bincount(blk, weights=unmeasured, minlength=nb) / vol).astype(np.float32)


def test_campaign_sorties_carry_the_map_over() -> None:
    s = 3
    cfg = small_config(max_steps=14, campaign_sorties=s)
    n, k = 3, 2
    env = SwarmScanEnv(cfg, n, k, seed=4)
    env.reset()
    lay = vec_layout(cfg)["coarse_unmeasured"]
    rng = np.random.default_rng(1)
    world0 = env.world_idx.copy()
    home0 = env.home_vox.copy()
    seen = []
    continued = 0
    for _ in range(4 * s * cfg.max_steps):
        before = env.measured_count.copy()
        sortie = env.sortie.copy()
        widx = env.world_idx.copy()
        env.step(_actions(rng, env.num_envs, 0.1))
        st = env.pop_episode_stats()
        seen += [(int(w), int(x)) for w, x in zip(st["world_row"], st["sortie"], strict=True)]
        for w in np.flatnonzero(env.world_ended):
            rows = slice(w * k, (w + 1) * k)
            if sortie[w] < s:  # the next sortie: same world and launch, the map kept, fresh batteries
                continued += 1
                assert env.sortie[w] == sortie[w] + 1 and env.world_idx[w] == widx[w]
                assert env.measured_count[w] >= before[w] > 0
                np.testing.assert_array_equal(env.leader_vox[rows], env.home_vox[rows])
                assert np.all(env.battery_frac[rows] == 1.0) and np.all(env.step_idx[rows] == 0)
                # The observation is the one a reset onto this map and launch gives.
                ref = SwarmScanEnv(cfg, n, k, seed=0, autoreset=False)
                launch = np.concatenate([env.home_vox, env._home_bearing[:, None]], axis=1)
                ro = ref.reset(
                    options={
                        "world_idx": env.world_idx,
                        "measured": env.measured(),
                        "launch": launch.reshape(n, k, 4),
                    }
                )
                np.testing.assert_array_equal(env.obs["map"][rows], ro["map"][rows])
                np.testing.assert_array_equal(env.obs["vec"][rows], ro["vec"][rows])
                np.testing.assert_allclose(
                    env.obs["vec"][rows][:, lay], _coarse_from_map(env, w)[None].repeat(k, 0), atol=1e-6
                )
            else:  # a fresh campaign
                assert env.sortie[w] == 1
                assert env.measured_count[w] < before[w]
    assert continued >= n
    by_world = {}
    for w, x in seen:
        by_world.setdefault(w, []).append(x)
    for w, xs in by_world.items():  # each pair's sortie numbers run 1, 1, 2, 2, ..., S, S, 1, 1, ...
        assert xs[: 2 * s] == sorted(xs[: 2 * s]) and set(xs) <= set(range(1, s + 1)), w
    assert any(env.world_idx != world0) or any((env.home_vox != home0).ravel())


def test_campaign_sorties_off_by_default_and_refused_by_the_single_pair_env() -> None:
    assert small_config().campaign_sorties == 1
    with pytest.raises(ValueError, match="campaign_sorties"):
        small_config(campaign_sorties=65)
    with pytest.raises(EnvError, match="campaign_sorties = 2"):
        BatchedScanEnv(dataclasses.replace(small_config(), campaign_sorties=2), 1, 0)
