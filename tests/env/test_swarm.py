"""SwarmScanEnv: K = 1 is BatchedScanEnv, K > 1 agrees with the slow reference, separation, reset options."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import actions as A
from lfscan_cli.env.batched import BatchedScanEnv
from lfscan_cli.env.swarm import SwarmScanEnv, strip_bounds
from lfscan_cli.env.swarm_reference import SwarmReference
from lfscan_cli.errors import EnvError
from tests.env.conftest import flat_world, small_config


def _actions(rng, n, p_return=0.03):
    a = rng.integers(0, 8, size=n)
    a[rng.random(n) < p_return] = A.RETURN
    return a


def test_one_pair_is_the_batched_env_step_for_step() -> None:
    cfg = small_config(max_steps=25)
    n = 6
    batch, swarm = BatchedScanEnv(cfg, n, 3), SwarmScanEnv(cfg, n, 1, 3)
    ob, osw = batch.reset(), swarm.reset()
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(160):
        np.testing.assert_array_equal(ob["map"], osw["map"][:, :3], err_msg=f"step {t}")
        np.testing.assert_array_equal(ob["vec"], osw["vec"], err_msg=f"step {t}")
        assert not osw["map"][:, 3].any()
        a = _actions(rng, n)
        ob, rb, tb, trb = batch.step(a)
        osw, rs, ts, trs = swarm.step(a)
        np.testing.assert_array_equal(rb, rs)
        np.testing.assert_array_equal(tb, ts)
        np.testing.assert_array_equal(trb, trs)
        sb, ss = batch.pop_episode_stats(), swarm.pop_episode_stats()
        for k, v in sb.items():
            np.testing.assert_array_equal(v, ss[k], err_msg=k)
        ended += len(sb["env_idx"])
    assert ended >= n


def _pair_positions(env: SwarmScanEnv) -> np.ndarray:
    return np.stack([env.leader_vox, env.follower_vox], axis=1).reshape(env.num_worlds, env.pairs, 2, 3)


def _min_separation_sq(env: SwarmScanEnv) -> int:
    """Least squared distance between two UAVs of different live pairs of one world (big if none)."""
    pos, live = _pair_positions(env), env.live.reshape(env.num_worlds, env.pairs)
    best = 10**9
    for i in range(env.num_worlds):
        for p in range(env.pairs):
            for q in range(p + 1, env.pairs):
                if live[i, p] and live[i, q]:
                    d = pos[i, p][:, None] - pos[i, q][None]
                    best = min(best, int((d * d).sum(-1).min()))
    return best


@pytest.mark.parametrize(("pairs", "separation"), [(2, 4), (3, 3)])
def test_several_pairs_agree_with_the_slow_reference(pairs: int, separation: int) -> None:
    cfg = small_config(max_steps=40, separation_vox=separation, r_separation=3.0)
    n = 6
    env = SwarmScanEnv(cfg, n, pairs, seed=5, autoreset=False)
    rng = np.random.default_rng(pairs)
    blocks = new_total = 0
    for episode in range(3):
        obs = env.reset() if episode == 0 else env.reset(seed=None)
        launch = np.concatenate([env.leader_vox, env.bearing_idx[:, None]], axis=1).reshape(n, pairs, 4)
        ref = SwarmReference(cfg, env._pool_occ[env.world_idx], launch, np.zeros((n, *cfg.world.shape), bool))
        assert _min_separation_sq(env) >= separation**2
        for t in range(cfg.max_steps + 1):
            for i in range(n):
                for p in range(pairs):
                    if env.live[i * pairs + p]:
                        o = ref.observation(i, p)
                        np.testing.assert_array_equal(
                            obs["map"][i * pairs + p], o["map"], err_msg=f"{t} {i} {p}"
                        )
                        np.testing.assert_allclose(obs["vec"][i * pairs + p], o["vec"], atol=1e-6)
            np.testing.assert_array_equal(env.measured(), ref.meas)
            if env.world_done.all():
                break
            a = rng.integers(0, 8, size=env.num_envs)
            a[rng.random(env.num_envs) < 0.02] = A.RETURN
            obs, rew, term, trunc = env.step(a)
            r_ref, te_ref, tr_ref = ref.step(a)
            np.testing.assert_allclose(rew, r_ref, rtol=1e-6, atol=1e-6, err_msg=f"step {t}")
            np.testing.assert_array_equal(term, te_ref)
            np.testing.assert_array_equal(trunc, tr_ref)
            np.testing.assert_array_equal(env.live, np.array(ref.live).reshape(-1))
            assert _min_separation_sq(env) >= separation**2
            new_total += int(rew.sum() > 0)
        stats = env.pop_episode_stats()
        blocks += int(stats["separation_blocks"].sum())
        assert len(stats["env_idx"]) == env.num_envs  # every pair's sortie ended once
    assert env.world_done.all()
    assert blocks > 0  # the separation rule was exercised


def test_a_move_toward_another_pair_is_blocked_and_penalised() -> None:
    cfg = small_config(max_steps=50, separation_vox=3, r_separation=5.0, coarse_blocks=(0, 0, 0))
    world = flat_world((12, 12, 6))
    env = SwarmScanEnv(cfg, 1, 2, seed=0, worlds=[world])
    # Pair 1 faces pair 2 across 4 voxels (followers east of their leaders).
    launch = np.array([[[2, 1, 2, 2], [6, 1, 2, 2]]])
    obs = env.reset(options={"launch": launch})
    w = cfg.window_vox
    obs, rew, _, _ = env.step(np.array([A.NORTH, A.SOUTH]))
    # Both proposed rows would be 2 apart (< 3): both blocked, both penalised.
    assert env.leader_vox[0, 0] == 2 and env.leader_vox[1, 0] == 6
    assert np.all(rew < -4.9)
    # Pair 2 moves away, pair 1 sideways; then pair 1 north as pair 2 comes south: 3.2 voxels apart, allowed.
    env.step(np.array([A.EAST, A.NORTH]))
    assert env.leader_vox[0].tolist() == [2, 2, 2] and env.leader_vox[1].tolist() == [7, 1, 2]
    env.step(np.array([A.NORTH, A.SOUTH]))
    assert env.leader_vox[0].tolist() == [3, 2, 2] and env.leader_vox[1].tolist() == [6, 1, 2]
    # The other pair's UAVs are in the window's 4th channel and obstacles in the policies' state.
    rel = env.leader_vox[1] - env.leader_vox[0] + w // 2
    assert obs["map"].shape[1] == 4 and env.obs["map"][0, 3][tuple(rel)] == 1
    # Pair 2 sees pair 1's leader; pair 1's follower is 4 voxels east of its window centre.
    assert env.obs["map"][0, 3].sum() == 2 and env.obs["map"][1, 3].sum() == 1
    st = env.state
    assert st.occupied[0][tuple(env.leader_vox[1])] and not st.occupied[1][tuple(env.leader_vox[1])]


def test_reset_options_carry_a_measured_map_and_a_launch() -> None:
    cfg = small_config(max_steps=20)
    env = SwarmScanEnv(cfg, 2, 2, seed=1, autoreset=False)
    env.reset(options={"world_idx": [1, 2]})
    assert list(env.world_idx) == [1, 2]
    launch = np.concatenate([env.leader_vox, env.bearing_idx[:, None]], axis=1).reshape(2, 2, 4)
    rng = np.random.default_rng(0)
    while not env.world_done.all():
        env.step(rng.integers(0, 6, size=4))
    first = env.measured()
    cov1 = env.coverage.copy()
    env.reset(options={"world_idx": [1, 2], "measured": first, "launch": launch})
    np.testing.assert_array_equal(env.home_vox.reshape(2, 2, 3), launch[..., :3])
    assert np.all(env.coverage >= cov1) and np.all(env.battery_frac == 1.0)
    assert np.all(env.measured() >= first)
    for pk in range(2):
        lo, hi = strip_bounds(cfg.world.size_n_vox, 2, pk, cfg.separation_vox)
        assert np.all((launch[:, pk, 0] >= lo) & (launch[:, pk, 0] < hi))
    with pytest.raises(EnvError, match="unknown reset option"):
        env.reset(options={"map": first})
    with pytest.raises(EnvError, match="measured must have shape"):
        env.reset(options={"measured": first[:1]})
    bad = launch.copy()
    bad[0, 1] = bad[0, 0]
    with pytest.raises(EnvError, match="closer than the separation"):
        env.reset(options={"launch": bad})


def test_idle_pairs_wait_for_their_world_then_it_resets() -> None:
    cfg = small_config(max_steps=10)
    env = SwarmScanEnv(cfg, 2, 2, seed=2)
    env.reset()
    a = np.zeros(4, dtype=np.int64)
    a[0] = A.RETURN
    _, rew, term, _ = env.step(a)
    assert term[0] and not env.live[0] and env.live[1]
    before = env.obs["vec"][0].copy()
    _, rew, term, trunc = env.step(np.full(4, A.NORTH))
    assert rew[0] == 0 and not term[0] and not env.acted[0] and env.acted[1]
    np.testing.assert_array_equal(env.obs["vec"][0], before)
    for _ in range(20):
        env.step(np.full(4, A.ORBIT_CW))
    assert env.live.all()  # both worlds ended at the step limit and started again


def test_the_single_pair_env_refuses_several_pairs() -> None:
    with pytest.raises(EnvError, match="env.pairs = 2"):
        BatchedScanEnv(small_config(pairs=2), 1, 0)
    assert SwarmScanEnv(small_config(pairs=2), 1, seed=0).pairs == 2  # the config's pairs by default
