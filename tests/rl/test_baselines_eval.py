"""Baselines act validly through the Policy interface; evaluation is comparable and its JSON complete."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import BatchedScanEnv, valid_action_mask
from lfscan_cli.env.actions import RETURN
from lfscan_cli.env.lookahead import new_voxels_after
from lfscan_cli.errors import ConfigError
from lfscan_cli.rl.baselines import BASELINES
from lfscan_cli.rl.evaluate import EVAL_WORLD_SEED, eval_world_seeds, evaluate, mean_ci95, wilson_ci95
from lfscan_cli.rl.policy import Policy, make_baseline
from tests.rl.conftest import tiny_env_config


@pytest.mark.parametrize("name", BASELINES)
def test_baseline_acts_validly_for_whole_episodes(name: str) -> None:
    cfg = tiny_env_config()
    pol = make_baseline(name, cfg, seed=0)
    assert isinstance(pol, Policy) and pol.name == name
    env = BatchedScanEnv(cfg, 12, 5)
    obs = env.reset(seed=5)
    pol.reset(np.ones(12, dtype=bool))
    for _ in range(120):
        a = pol.act(obs, env.state)
        assert a.shape == (12,) and a.dtype == np.int64
        mask = valid_action_mask(env.state, cfg)
        assert mask[np.arange(12), a].all(), f"{name} chose a blocked action"
        obs, _, term, trunc = env.step(a)
        pol.reset(term | trunc)
    stats = env.pop_episode_stats()
    assert (stats["collisions"] == 0).all() and (stats["boundary_hits"] == 0).all()


def test_greedy_gain_matches_env_step() -> None:
    """The one-step lookahead counts exactly the voxels the env then measures."""
    cfg = tiny_env_config()
    env = BatchedScanEnv(cfg, 16, 2)
    env.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(30):
        gains = new_voxels_after(env.state, cfg)
        mask = valid_action_mask(env.state, cfg)
        a = np.array([rng.choice(np.flatnonzero(m[:8])) for m in mask])
        before = env.measured_count.copy()
        _, _, term, trunc = env.step(a)
        live = ~(term | trunc)
        np.testing.assert_array_equal((env.measured_count - before)[live], gains[np.arange(16), a][live])


def test_lawnmower_and_greedy_return_home_safely() -> None:
    cfg = tiny_env_config(max_steps=400)
    for name in ("lawnmower", "greedy"):
        s = evaluate(make_baseline(name, cfg, 0), cfg, episodes=20).summary()
        assert s["returned_rate"] == 1.0 and s["depleted_rate"] == 0.0, (name, s)
    r = evaluate(make_baseline("random", cfg, 0), cfg, episodes=20).per_episode
    assert r["steps"].mean() < 30  # random returns to launch early (1 in 9 per step)


def test_baselines_rank_as_expected_on_default_worlds() -> None:
    from lfscan_cli.env import EnvConfig

    cfg = EnvConfig()
    cov = {
        n: evaluate(make_baseline(n, cfg, 0), cfg, episodes=24).summary()["coverage_mean"] for n in BASELINES
    }
    assert cov["random"] < cov["lawnmower"] and cov["random"] < cov["greedy"]
    assert cov["lawnmower"] > 0.03


def test_eval_is_held_out_and_reproducible() -> None:
    cfg = tiny_env_config()
    seeds = eval_world_seeds(30, 3)
    assert min(seeds) >= EVAL_WORLD_SEED and len(set(seeds)) == 30
    assert not set(seeds) & set(eval_world_seeds(30, 4))
    # The deterministic lawnmower gives the same episodes however they are batched.
    a = evaluate(make_baseline("lawnmower", cfg, 0), cfg, episodes=30, seed=3, batch=7)
    b = evaluate(make_baseline("lawnmower", cfg, 0), cfg, episodes=30, seed=3)
    for k in ("coverage", "reward", "steps", "world_idx"):
        np.testing.assert_array_equal(a.per_episode[k], b.per_episode[k])
    assert b.summary()["distinct_worlds"] == 30
    np.testing.assert_array_equal(b.per_episode["world_idx"], np.asarray(seeds))
    c = evaluate(make_baseline("lawnmower", cfg, 0), cfg, episodes=30, seed=4)
    assert not np.array_equal(b.per_episode["coverage"], c.per_episode["coverage"])
    g1 = evaluate(make_baseline("greedy", cfg, 0), cfg, episodes=30, seed=3)
    g2 = evaluate(make_baseline("greedy", cfg, 0), cfg, episodes=30, seed=3)
    np.testing.assert_array_equal(g1.per_episode["coverage"], g2.per_episode["coverage"])


def test_intervals() -> None:
    m, lo, hi = mean_ci95(np.array([1.0, 2.0, 3.0, 4.0]))
    assert m == 2.5 and lo == pytest.approx(2.5 - 3.182446 * np.std([1, 2, 3, 4], ddof=1) / 2, rel=1e-5)
    lo, hi = wilson_ci95(0, 100)
    assert lo == pytest.approx(0.0, abs=1e-12) and 0.03 < hi < 0.04
    lo, hi = wilson_ci95(100, 100)
    assert hi == 1.0 and 0.96 < lo < 0.97


def test_unknown_baseline() -> None:
    with pytest.raises(ConfigError, match="unknown baseline"):
        make_baseline("spiral", tiny_env_config())


def test_eval_cli_json_keys(run_cli, tmp_path) -> None:
    r = run_cli("eval", "--baseline", "lawnmower", "--episodes", "10", "--json")
    assert r.code == 0, r.err
    d = r.json()
    for key in (
        "episodes",
        "coverage_mean",
        "coverage_ci95",
        "reward_mean",
        "returned_rate",
        "collisions_mean",
        "boundary_hits_mean",
        "depleted_rate",
        "steps_mean",
    ):
        assert key in d
    assert d["episodes"] == 10 and d["coverage_ci95"][0] <= d["coverage_mean"] <= d["coverage_ci95"][1]
    r = run_cli("eval", "--baseline", "greedy", "--episodes", "4")
    assert r.code == 0 and "coverage" in r.out and "returned-home rate" in r.out


def test_eval_cli_fixed_world(run_cli, tmp_path) -> None:
    from lfscan_cli.world import generate_world, save_world

    save_world(generate_world(tiny_env_config().world, 7), tmp_path / "w.npz")
    r = run_cli(
        "eval", "--baseline", "greedy", "--episodes", "6", "--world", str(tmp_path / "w.npz"), "--json"
    )
    assert r.code == 0, r.err
    assert r.json()["distinct_worlds"] == 1


def test_eval_cli_errors(run_cli) -> None:
    assert run_cli("eval").code == 1
    r = run_cli("eval", "--baseline", "nope")
    assert r.code == 1 and "unknown baseline" in r.err
    assert run_cli("eval", "--baseline", "random", "--episodes", "0").code == 1


def test_return_is_chosen_when_battery_is_low() -> None:
    cfg = tiny_env_config()
    env = BatchedScanEnv(cfg, 4, 0)
    env.reset(seed=0)
    env.battery_frac[:] = 0.01
    for name in ("lawnmower", "greedy"):
        a = make_baseline(name, cfg, 0).act(env.obs, env.state)
        assert (a == RETURN).all(), name
