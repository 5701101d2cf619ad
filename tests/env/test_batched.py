"""The batched env: batched == N singles, observation windows, rewards, batteries, episode ends."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import actions as A
from lfscan_cli.env.batched import BatchedScanEnv
from lfscan_cli.env.battery import step_drain_frac
from lfscan_cli.env.gym_env import LeaderFollowerScanEnv
from lfscan_cli.env.observation import build_observation, rtl_cost_frac, valid_action_mask, vec_layout
from lfscan_cli.errors import EnvError
from tests.env.conftest import flat_world, small_config


def _actions(rng, n, steps, p_return=0.02):
    a = rng.integers(0, 8, size=(steps, n))
    a[rng.random((steps, n)) < p_return] = A.RETURN
    return a


def test_batched_equals_single_envs_step_for_step() -> None:
    cfg = small_config(max_steps=25)
    n, seed, steps = 5, 11, 90
    batch = BatchedScanEnv(cfg, num_envs=n, seed=seed)
    singles = [BatchedScanEnv(cfg, num_envs=1) for _ in range(n)]
    gyms = [LeaderFollowerScanEnv(cfg) for _ in range(n)]
    obs = batch.reset(seed=seed)
    for i, (s, g) in enumerate(zip(singles, gyms, strict=True)):
        o = s.reset(seed=seed + i)
        og, _ = g.reset(seed=seed + i)
        for k in ("map", "vec"):
            np.testing.assert_array_equal(obs[k][i], o[k][0])
            np.testing.assert_array_equal(obs[k][i], og[k])
    acts = _actions(np.random.default_rng(0), n, steps)
    ended = 0
    for t in range(steps):
        obs, rew, term, trunc = batch.step(acts[t])
        stats = batch.pop_episode_stats()
        for i, (s, g) in enumerate(zip(singles, gyms, strict=True)):
            o, r, te, tr = s.step(acts[t, i : i + 1])
            for k in ("map", "vec"):
                np.testing.assert_array_equal(obs[k][i], o[k][0], err_msg=f"step {t} env {i} {k}")
            assert rew[i] == r[0] and term[i] == te[0] and trunc[i] == tr[0]
            og, rg, teg, trg, info = g.step(int(acts[t, i]))
            assert rg == pytest.approx(float(rew[i])) and teg == bool(term[i]) and trg == bool(trunc[i])
            if te[0] or tr[0]:
                ended += 1
                s_stats = s.pop_episode_stats()
                j = int(np.flatnonzero(stats["env_idx"] == i)[0])
                for key, v in s_stats.items():
                    if key != "env_idx":
                        assert v[0] == stats[key][j], key
                        assert info[key] == pytest.approx(stats[key][j]), key
                np.testing.assert_array_equal(og["map"], batch.final_obs["map"][i])
                og, _ = g.reset()  # next episode of the same stream
            np.testing.assert_array_equal(og["map"], obs["map"][i])
            np.testing.assert_array_equal(og["vec"], obs["vec"][i])
    assert ended >= n  # auto-resets were exercised


def test_same_seed_same_rollout_other_seed_differs() -> None:
    cfg = small_config()
    acts = _actions(np.random.default_rng(1), 8, 30)

    def run(seed):
        env = BatchedScanEnv(cfg, num_envs=8, seed=seed)
        env.reset()
        out = [env.obs["vec"].copy()]
        for a in acts:
            env.step(a)
            out.append(env.obs["vec"].copy())
        return np.stack(out)

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def test_observation_matches_direct_slicing_and_pure_function() -> None:
    cfg = small_config()
    env = BatchedScanEnv(cfg, num_envs=6, seed=2)
    env.reset()
    rng = np.random.default_rng(5)
    w = cfg.window_vox
    h = w // 2
    for _ in range(25):
        env.step(rng.integers(0, 8, size=6))
        st = env.state
        pure = build_observation(st, env.config)
        np.testing.assert_array_equal(pure["map"], env.obs["map"])
        np.testing.assert_allclose(pure["vec"], env.obs["vec"], atol=1e-6)
        for i in range(6):
            occ = st.occupied[i]
            for _ in range(20):
                c = rng.integers(0, w, size=3)
                v = st.leader_vox[i] + c - h
                inside = np.all((v >= 0) & (v < occ.shape))
                want_obst = (not inside) or occ[tuple(v)]
                want_meas = inside and st.measured[i][tuple(v)]
                assert env.obs["map"][i, 0][tuple(c)] == want_obst
                assert env.obs["map"][i, 1][tuple(c)] == want_meas
            f = env.obs["map"][i, 2]
            assert f.sum() == 1
            np.testing.assert_array_equal(np.argwhere(f)[0] - h, st.follower_vox[i] - st.leader_vox[i])
    vec = env.obs["vec"]
    assert vec.min() >= -1 and vec.max() <= 1
    assert env.observation_space.contains(env.obs)


def _drain(cfg, action, moved=True, bearing_idx=0):
    """The env's battery rule for one pair's step (env/battery.py; checked there by hand)."""
    d = step_drain_frac(cfg, np.array([action]), np.array([moved]), np.array([bearing_idx]), np.zeros((1, 2)))
    return float(d[0, 0]), float(d[0, 1])


def test_reward_decomposition_scan_and_energy(flat_env) -> None:
    env, cfg = flat_env, flat_env.config
    env.place(0, [5, 4, 2], 2, home_vox=[5, 4, 2], battery_frac=[1.0, 1.0])
    env._measured_padded[:] = False
    if env._bit_windows is not None:
        env._bit_windows.measured_words[:] = 0  # a clean slate for counting
    env._measured_count[:] = 0
    _, rew, term, trunc = env.step(np.array([A.NORTH]))
    dl, df = _drain(cfg, A.NORTH)
    # Beam east from (6,4,2) to (6,7,2): 4 new voxels.
    assert env.measured_count[0] == 4 and env.state.measured[0].sum() == 4
    assert rew[0] == pytest.approx(4 * cfg.r_scan - cfg.r_energy * (dl + df), rel=1e-5)
    assert env.battery_frac[0].tolist() == pytest.approx([1 - dl, 1 - df], abs=1e-6)
    assert not term[0] and not trunc[0]
    # Same place again (south then north): nothing new, only energy.
    env.step(np.array([A.SOUTH]))
    _, rew, _, _ = env.step(np.array([A.NORTH]))
    assert rew[0] == pytest.approx(-cfg.r_energy * (dl + df), rel=1e-5)


def test_climb_costs_more_than_descend_and_follower_differs(flat_env) -> None:
    env, cfg = flat_env, flat_env.config
    env.place(0, [5, 4, 2], 2, home_vox=[5, 4, 2], battery_frac=[1.0, 1.0])
    env.step(np.array([A.UP]))
    up = 1.0 - env.battery_frac[0].astype(np.float64)
    env.place(0, [5, 4, 3], 2, home_vox=[5, 4, 3], battery_frac=[1.0, 1.0])
    env.step(np.array([A.DOWN]))
    down = 1.0 - env.battery_frac[0].astype(np.float64)
    assert (up > down).all() and up[1] != up[0]
    assert up.tolist() == pytest.approx(list(_drain(cfg, A.UP)), abs=1e-6)


def test_blocked_moves_leave_the_pair_in_place() -> None:
    world = flat_world()
    world.occupied[6, 4, 1:4] = True  # a pillar just north of the leader
    cfg = small_config()
    env = BatchedScanEnv(cfg, num_envs=1, seed=0, world=world)
    env.reset()
    env.place(0, [5, 4, 2], 2, home_vox=[5, 4, 2], battery_frac=[1.0, 1.0])
    before = (env.leader_vox.copy(), env.follower_vox.copy())
    _, rew, _, _ = env.step(np.array([A.NORTH]))
    np.testing.assert_array_equal(env.leader_vox, before[0])
    np.testing.assert_array_equal(env.follower_vox, before[1])
    dl, df = _drain(cfg, A.NORTH, moved=False)
    assert rew[0] == pytest.approx(-cfg.r_collision * 1 - cfg.r_energy * (dl + df), rel=1e-5)
    # Only the follower (3 east of the leader) runs into the pillar: the pair still stays.
    env.place(0, [5, 1, 2], 2)
    _, rew, _, _ = env.step(np.array([A.NORTH]))
    assert env.leader_vox[0].tolist() == [5, 1, 2] and env.follower_vox[0].tolist() == [5, 4, 2]
    assert rew[0] == pytest.approx(-cfg.r_collision * 1 - cfg.r_energy * (dl + df), rel=1e-5)
    # North edge: leader and follower (east of it, same row) both leave -> 2 boundary hits.
    env.place(0, [11, 4, 2], 2)
    _, rew, _, _ = env.step(np.array([A.NORTH]))
    assert env.leader_vox[0].tolist() == [11, 4, 2]
    assert rew[0] == pytest.approx(-2 * cfg.r_boundary - cfg.r_energy * (dl + df), rel=1e-5)
    # Follower to the south (bearing 4): only the leader leaves.
    env.place(0, [11, 4, 2], 4)
    _, rew, _, _ = env.step(np.array([A.NORTH]))
    assert rew[0] == pytest.approx(-1 * cfg.r_boundary - cfg.r_energy * (dl + df), rel=1e-5)
    # Down into the ground: both collide.
    env.place(0, [5, 8, 1], 2)
    _, rew, _, _ = env.step(np.array([A.DOWN]))
    assert env.leader_vox[0].tolist() == [5, 8, 1]
    assert rew[0] == pytest.approx(-2 * cfg.r_collision - cfg.r_energy * (dl + df), rel=1e-5)
    stats = None
    env.step(np.array([A.RETURN]))
    stats = env.pop_episode_stats()
    assert stats["collisions"][0] == 4 and stats["boundary_hits"][0] == 3


def test_orbit_moves_the_follower_and_costs_its_arc() -> None:
    from lfscan_cli.world.geometry import orbit_arc_vox

    world = flat_world()
    cfg = small_config()
    env = BatchedScanEnv(cfg, num_envs=1, seed=0, world=world)
    env.reset()
    env.place(0, [5, 5, 2], 0, battery_frac=[1.0, 1.0])
    env.step(np.array([A.ORBIT_CW]))
    assert env.bearing_idx[0] == 1 and env.follower_vox[0].tolist() == [7, 7, 2]
    assert env.leader_vox[0].tolist() == [5, 5, 2]
    dl, df = _drain(cfg, A.ORBIT_CW, bearing_idx=0)
    assert (1.0 - env.battery_frac[0].astype(np.float64)).tolist() == pytest.approx([dl, df], abs=1e-6)
    env.step(np.array([A.ORBIT_CCW]))
    assert env.bearing_idx[0] == 0
    # Block the clockwise arc from bearing 0 with an obstacle on it: the orbit is refused.
    arc = orbit_arc_vox([5, 5, 2], 0, 1, 3)
    world.occupied[tuple(arc[1])] = True
    env2 = BatchedScanEnv(cfg, num_envs=1, seed=0, world=world)
    env2.reset()
    env2.place(0, [5, 5, 2], 0, battery_frac=[1.0, 1.0])
    assert not env2.action_masks()[0, A.ORBIT_CW] and env2.action_masks()[0, A.ORBIT_CCW]
    _, rew, _, _ = env2.step(np.array([A.ORBIT_CW]))
    assert env2.bearing_idx[0] == 0
    dl, df = _drain(cfg, A.ORBIT_CW, moved=False)
    assert rew[0] == pytest.approx(-cfg.r_collision - cfg.r_energy * (dl + df), rel=1e-5)
    # Orbit out of the grid: a boundary hit.
    env2.place(0, [9, 9, 2], 1)
    _, rew, _, _ = env2.step(np.array([A.ORBIT_CW]))
    assert env2.bearing_idx[0] == 1 and rew[0] == pytest.approx(
        -cfg.r_boundary - cfg.r_energy * (dl + df), rel=1e-5
    )


def test_return_to_launch_ends_and_costs_the_trip(flat_env) -> None:
    env, cfg = flat_env, flat_env.config
    env.place(0, [8, 4, 4], 2, home_vox=[2, 4, 1], battery_frac=[0.9, 0.8])
    cost = rtl_cost_frac(np.array([[8, 4, 4]]), np.array([[2, 4, 1]]), cfg)[0]
    assert cost[0] == pytest.approx(
        6 * cfg.leader_horizontal_frac_per_vox + 3 * cfg.leader_descend_frac_per_vox
    )
    obs, rew, term, trunc = env.step(np.array([A.RETURN]))
    assert term[0] and not trunc[0] and env.final_mask[0]
    stats = env.pop_episode_stats()
    assert stats["returned_home"][0] and not stats["depleted"][0] and stats["steps"][0] == 1
    assert stats["battery_leader"][0] == pytest.approx(0.9 - cost[0], rel=1e-5)
    assert stats["battery_follower"][0] == pytest.approx(0.8 - cost[1], rel=1e-5)
    assert rew[0] == pytest.approx(-cfg.r_energy * cost.sum(), rel=1e-5)
    lay = vec_layout(cfg)
    # Final obs: the pair at home; the returned obs is a fresh episode (full batteries, step 0).
    fv = env.final_obs["vec"][0]
    assert fv[lay["home_dist"]][0] == 0.0
    assert obs["vec"][0, lay["battery"]].tolist() == [1.0, 1.0] and obs["vec"][0, lay["step_frac"]][0] == 0.0


def test_depleted_battery_ends_with_penalty(flat_env) -> None:
    env, cfg = flat_env, flat_env.config
    # Far from home with a battery that cannot bring the follower back after one more move.
    need = rtl_cost_frac(np.array([[9, 4, 2]]), np.array([[2, 4, 2]]), cfg)[0]
    env.place(0, [8, 4, 2], 2, home_vox=[2, 4, 2], battery_frac=[1.0, float(need[1]) + 0.001])
    _, rew, term, trunc = env.step(np.array([A.NORTH]))
    assert term[0] and not trunc[0]
    stats = env.pop_episode_stats()
    assert stats["depleted"][0] and not stats["returned_home"][0]
    dl, df = _drain(cfg, A.NORTH)
    # The beam from (9,4,2) east measures 4 new voxels; the follower is the one depleted UAV.
    assert rew[0] == pytest.approx(4 * cfg.r_scan - cfg.r_battery * 1 - cfg.r_energy * (dl + df), rel=1e-4)
    # A reserve makes depletion come earlier.
    env.reset()
    env.config.battery_reserve_frac = 0.5
    env.place(0, [5, 4, 2], 2, home_vox=[5, 4, 2], battery_frac=[0.503, 1.0])
    _, _, term, _ = env.step(np.array([A.NORTH]))
    assert term[0] and env.pop_episode_stats()["depleted"][0]


def test_truncation_at_max_steps() -> None:
    cfg = small_config(max_steps=7)
    env = BatchedScanEnv(cfg, num_envs=3, seed=1, world=flat_world())
    env.reset()
    for t in range(7):
        env.place(
            np.arange(3), [[5, 4, 2]] * 3, [2, 2, 2], home_vox=[[5, 4, 2]] * 3, battery_frac=[[1, 1]] * 3
        )
        _, _, term, trunc = env.step(np.full(3, A.ORBIT_CW if t % 2 else A.ORBIT_CCW))
        assert not term.any()
        assert trunc.all() == (t == 6)
    stats = env.pop_episode_stats()
    assert stats["truncated"].all() and (stats["steps"] == 7).all() and not stats["returned_home"].any()
    assert (env.step_idx == 0).all()


def test_episode_stats_and_coverage() -> None:
    cfg = small_config(max_steps=30)
    env = BatchedScanEnv(cfg, num_envs=16, seed=3)
    env.reset()
    rng = np.random.default_rng(0)
    total = 0
    for _ in range(60):
        before = env.measured_count.copy()
        meas_sum_ok = env.state.measured.reshape(16, -1).sum(axis=1)
        np.testing.assert_array_equal(meas_sum_ok, before)
        assert not (env.state.measured & env.state.occupied).any()  # only free voxels are measured
        env.step(rng.integers(0, 9, size=16))
        s = env.pop_episode_stats()
        total += len(s["coverage"])
        np.testing.assert_allclose(s["coverage"], s["measured_vox"] / env.pool.free_count[s["world_idx"]])
        assert ((s["coverage"] >= 0) & (s["coverage"] <= 1)).all()
    assert total > 16
    assert (env.battery_frac >= 0).all() and (env.battery_frac <= 1).all()


def test_spawns_are_free_near_the_ground_and_varied() -> None:
    cfg = small_config()
    env = BatchedScanEnv(cfg, num_envs=64, seed=9)
    env.reset()
    st = env.state
    for i in range(64):
        occ = st.occupied[i]
        assert not occ[tuple(st.leader_vox[i])] and not occ[tuple(st.follower_vox[i])]
        top = env.worlds[env.world_idx[i]].ground_top_vox()[st.leader_vox[i, 0], st.leader_vox[i, 1]]
        assert top <= st.leader_vox[i, 2] <= top + cfg.spawn_max_agl_vox
    np.testing.assert_array_equal(st.home_vox, st.leader_vox)
    assert len(np.unique(env.world_idx)) > 1 and len(np.unique(st.leader_vox, axis=0)) > 32
    fixed = BatchedScanEnv(small_config(procedural=False), num_envs=16, seed=9)
    fixed.reset()
    assert (fixed.world_idx == 0).all() and len(fixed.worlds) == 1


def test_action_mask_matches_outcomes() -> None:
    cfg = small_config()
    env = BatchedScanEnv(cfg, num_envs=32, seed=4)
    env.reset()
    rng = np.random.default_rng(2)
    for _ in range(10):
        mask = env.action_masks()
        np.testing.assert_array_equal(mask, valid_action_mask(env.state, env.config))
        assert mask[:, A.RETURN].all()
        a = rng.integers(0, 8, size=32)
        before_l, before_b = env.leader_vox.copy(), env.bearing_idx.copy()
        env.step(a)
        moved = (env.leader_vox != before_l).any(axis=1) | (env.bearing_idx != before_b)
        alive = env.step_idx > 0  # not auto-reset this step
        np.testing.assert_array_equal(moved[alive], mask[np.arange(32), a][alive])


def test_bad_actions_raise() -> None:
    env = BatchedScanEnv(small_config(), num_envs=4, seed=0)
    with pytest.raises(EnvError, match="reset"):
        env.step(np.zeros(4, dtype=np.int64))
    env.reset()
    for bad, msg in [
        (np.zeros(3, dtype=np.int64), "shape"),
        (np.zeros((4, 1), dtype=np.int64), "shape"),
        (np.zeros(4, dtype=np.float32), "integers"),
        (np.array([0, 1, 9, 2]), "out of range"),
        (np.array([0, -1, 2, 2]), "out of range"),
        ("abcd", "shape"),
    ]:
        with pytest.raises(EnvError, match=msg):
            env.step(bad)
    with pytest.raises(EnvError):
        env.place(0, [-1, 0, 0], 0)
    with pytest.raises(EnvError):
        BatchedScanEnv(small_config(), num_envs=0)


def test_given_world_of_other_shape_adapts_config() -> None:
    env = BatchedScanEnv(small_config(), num_envs=2, seed=0, world=flat_world((10, 14, 8)))
    assert env.config.world.shape == (10, 14, 8)
    obs = env.reset()
    assert env.observation_space.contains(obs)


def test_byte_gather_fallback_matches_pure_function() -> None:
    # window 15 > 13 disables the bit-packed window path; both paths must give the same observation.
    cfg = small_config(window_vox=15)
    env = BatchedScanEnv(cfg, num_envs=4, seed=6)
    assert env._bit_windows is None
    env.reset()
    rng = np.random.default_rng(3)
    for _ in range(15):
        env.step(rng.integers(0, 9, size=4))
        pure = build_observation(env.state, env.config)
        np.testing.assert_array_equal(pure["map"], env.obs["map"])
        np.testing.assert_allclose(pure["vec"], env.obs["vec"], atol=1e-6)


def test_battery_accounting_over_a_random_flight() -> None:
    """Rebuild both batteries from the observed motion alone and compare with the env's."""
    from lfscan_cli.world.geometry import orbit_arc_length_vox

    cfg = small_config(max_steps=1000)
    env = BatchedScanEnv(cfg, num_envs=8, seed=2, world=flat_world())
    env.reset()
    want = np.ones((8, 2))
    rng = np.random.default_rng(7)
    for _ in range(60):
        a = rng.integers(0, 8, size=8)
        l0, b0 = env.leader_vox.copy(), env.bearing_idx.copy()
        env.step(a)
        assert not env.final_mask.any()
        d = env.leader_vox - l0
        for i in range(8):
            lh, fh = cfg.leader_hover_frac_per_step, cfg.follower_hover_frac_per_step
            if d[i, 2] > 0:
                lh += cfg.leader_climb_frac_per_vox
                fh += cfg.follower_climb_frac_per_vox
            elif d[i, 2] < 0:
                lh += cfg.leader_descend_frac_per_vox
                fh += cfg.follower_descend_frac_per_vox
            elif abs(d[i]).sum() == 1:
                lh += cfg.leader_horizontal_frac_per_vox
                fh += cfg.follower_horizontal_frac_per_vox
            if env.bearing_idx[i] != b0[i]:
                step = 1 if (env.bearing_idx[i] - b0[i]) % 8 == 1 else -1
                fh += (
                    orbit_arc_length_vox(int(b0[i]), step, cfg.spacing_vox)
                    * cfg.follower_horizontal_frac_per_vox
                )
            want[i] -= (lh, fh)
    np.testing.assert_allclose(env.battery_frac, want, atol=2e-5)
    assert (want[:, 1] < want[:, 0]).all()  # the follower pays more on this pair


def test_snapshot_restore_replays_exactly_and_refuses_another_env() -> None:
    from lfscan_cli.errors import EnvError

    env = BatchedScanEnv(small_config(max_steps=30), num_envs=6, seed=3)
    env.reset()
    rng = np.random.default_rng(0)
    for a in rng.integers(0, 9, size=(10, 6)):
        env.step(a)
    env.pop_episode_stats()  # a snapshot holds state, not the queue of finished episodes
    snap = env.snapshot()
    actions = rng.integers(0, 9, size=(25, 6))

    def run():
        out = []
        for a in actions:
            obs, rew, term, trunc = env.step(a)
            out.append((obs["map"].copy(), obs["vec"].copy(), rew.copy(), term.copy(), trunc.copy()))
        return out, env.pop_episode_stats()

    first, stats1 = run()
    env.restore(snap)
    second, stats2 = run()
    for x, y in zip(first, second, strict=True):
        for a, b in zip(x, y, strict=True):
            np.testing.assert_array_equal(a, b)
    for k in stats1:
        np.testing.assert_array_equal(stats1[k], stats2[k])
    other = BatchedScanEnv(small_config(max_steps=30), num_envs=5, seed=3)
    with pytest.raises(EnvError, match="leader_vox"):
        other.restore(snap)
