"""Bad input to train, eval, sweep and plot training fails fast with one line, before any work.

Every case here was an internal error, a half-made run folder or a silently accepted value before;
none of them trains anything.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfscan_cli.errors import ConfigError
from lfscan_cli.rl import sweep
from lfscan_cli.rl.evaluate import EvalResult, wilson_ci95
from lfscan_cli.rl.run import train_config_from_dict, with_overrides

SWEEP_TINY = (
    "--gammas",
    "0.9",
    "--lrs",
    "1e-4",
    "--depths",
    "2",
    "--budget-episodes",
    "1",
    "--eval-episodes",
    "1",
)


def _one_line_error(r) -> str:
    assert r.code == 1, (r.out, r.err)
    assert "internal error" not in r.err and "Traceback" not in r.err
    assert len(r.err.strip().splitlines()) == 1, r.err
    assert r.out == ""
    return r.err


@pytest.mark.parametrize(
    "args",
    [
        ("eval", "--baseline", "random", "--episodes", "1", "--seed", "-1"),
        ("train", "--seed", "-1", "--episodes", "1"),
        ("sweep", "--seed", "-1", *SWEEP_TINY),
    ],
)
def test_negative_seed_is_refused_everywhere(run_cli, tmp_path, args) -> None:
    extra = ("-o", str(tmp_path / "run")) if args[0] == "train" else ()
    err = _one_line_error(run_cli(*args, *extra))
    assert "seed" in err and "-1" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("option", "value", "needle"),
    [
        ("--lr", "nan", "ppo.lr"),
        ("--lr", "0", "ppo.lr"),
        ("--lr", "inf", "ppo.lr"),
        ("--gamma", "0", "ppo.gamma"),
        ("--gamma", "1.5", "ppo.gamma"),
        ("--gamma", "nan", "ppo.gamma"),
        ("--clip", "0", "ppo.clip_coef"),
        ("--clip", "-0.2", "ppo.clip_coef"),
        ("--num-envs", "0", "num_envs"),
        ("--threads", "0", "torch_threads"),
        ("--depth", "0", "depth"),
    ],
)
def test_bad_train_settings_fail_before_the_run_folder_exists(
    run_cli, tmp_path, option, value, needle
) -> None:
    run = tmp_path / "X"
    err = _one_line_error(run_cli("train", option, value, "--episodes", "1", "-o", run))
    assert needle in err
    assert not run.exists()


@pytest.mark.parametrize(
    ("table", "key", "value", "needle"),
    [
        ("ppo", "rollout_steps", 0, "ppo.rollout_steps"),
        ("ppo", "minibatches", 0, "ppo.minibatches"),
        ("ppo", "update_epochs", 0, "ppo.update_epochs"),
        ("ppo", "gae_lambda", 1.5, "ppo.gae_lambda"),
        ("ppo", "ent_coef", -1.0, "ppo.ent_coef"),
        ("ppo", "max_grad_norm", 0.0, "ppo.max_grad_norm"),
        ("ppo", "reward_scale", math.nan, "ppo.reward_scale"),
        ("train", "torch_threads", 0, "train.torch_threads"),
        ("train", "env_steps", 0, "train.env_steps"),
        ("train", "checkpoint_every_s", -1.0, "train.checkpoint_every_s"),
        ("network", "center_vox", 15, "network.center_vox"),
    ],
)
def test_whole_config_is_validated(table, key, value, needle) -> None:
    # Refused where the config is read (every table checks its fields when it is built).
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        train_config_from_dict({table: {key: value}})


def test_defaults_validate() -> None:
    with_overrides(train_config_from_dict({}))


def test_run_folder_that_is_a_file_is_one_line(run_cli, tmp_path) -> None:
    f = tmp_path / "existing_file"
    f.write_text("keep me")
    err = _one_line_error(run_cli("train", "-o", f, "--episodes", "1"))
    assert str(f) in err and "file" in err
    assert f.read_text() == "keep me"
    err = _one_line_error(run_cli("train", "-o", f / "run", "--episodes", "1"))
    assert "is a file" in err


def test_non_empty_run_folder_is_refused_not_overwritten(run_cli, tmp_path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    err = _one_line_error(run_cli("train", "-o", run, "--episodes", "1"))
    # Not a run folder: --resume would not help, so the message does not offer it.
    assert "not empty" in err and "--resume" not in err
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]


def test_sweep_csv_target_is_checked_before_training(run_cli, tmp_path) -> None:
    err = _one_line_error(run_cli("sweep", "--csv", tmp_path, *SWEEP_TINY))
    assert "is a folder" in err
    blocker = tmp_path / "file"
    blocker.write_text("")
    err = _one_line_error(run_cli("sweep", "--csv", blocker / "sweep.csv", *SWEEP_TINY))
    assert "not a folder" in err


def test_sweep_bad_grid_value_fails_before_training(run_cli) -> None:
    err = _one_line_error(
        run_cli("sweep", "--gammas", "0.9,2", "--lrs", "1e-4", "--depths", "2", "--budget-episodes", "1")
    )
    assert "--gammas" in err and "2.0" in err and "(0, 1]" in err
    err = _one_line_error(run_cli("sweep", "--workers", "0", *SWEEP_TINY))
    assert "--workers" in err


@pytest.mark.parametrize(
    "address", ["bogus", "bogus:", "bogus:0", "bogus:99999", ":80", "ray://", "http://x"]
)
def test_ray_address_form_is_checked(address) -> None:
    with pytest.raises(ConfigError, match="--address"):
        sweep.ray_address_endpoint(address)


def test_ray_address_forms_accepted() -> None:
    assert sweep.ray_address_endpoint("auto") is None
    assert sweep.ray_address_endpoint("10.0.0.2:6379") == ("10.0.0.2", 6379)
    assert sweep.ray_address_endpoint("ray://head:10001") == ("head", 10001)


def test_sweep_ray_unreachable_address_fails_fast(run_cli) -> None:
    pytest.importorskip("ray")
    import time

    t0 = time.monotonic()
    # Port 1 on the loopback: nothing listens there, so the connection is refused at once.
    err = _one_line_error(run_cli("sweep", "--backend", "ray", "--address", "127.0.0.1:1", *SWEEP_TINY))
    assert time.monotonic() - t0 < 10
    assert "cannot reach the Ray cluster at 127.0.0.1:1" in err


def test_eval_world_file_as_policy_names_it(run_cli, tmp_path) -> None:
    w = tmp_path / "w7.npz"
    w.write_bytes(b"")
    err = _one_line_error(run_cli("eval", w))
    assert str(w) in err and "--world" in err
    err = _one_line_error(run_cli("eval", tmp_path / "missing.npz"))
    assert "missing.npz" in err and "--world" in err


def test_unknown_world_key_names_the_world_table() -> None:
    with pytest.raises(ConfigError) as e:
        train_config_from_dict({"world": {"size_n_vox": 10, "bogus_key": 1}})
    assert (
        "[world]" in str(e.value) and "bogus_key" in str(e.value) and "env" not in str(e.value).split(":")[0]
    )
    with pytest.raises(ConfigError, match=r"\[ppo\]"):
        train_config_from_dict({"ppo": {"lr_typo": 1}})
    with pytest.raises(ConfigError, match=r"\[env\.world\]"):
        train_config_from_dict({"env": {"world": {"bogus_key": 1}}})


def test_given_world_table_still_applies() -> None:
    cfg = train_config_from_dict({"world": {"size_n_vox": 24}})
    assert cfg.env.world.size_n_vox == 24


@pytest.mark.parametrize("n", [1, 2, 3, 7, 10, 100])
def test_rate_intervals_stay_in_unit_interval(n) -> None:
    assert wilson_ci95(0, n)[0] == 0.0
    assert wilson_ci95(n, n)[1] == 1.0
    for k in range(n + 1):
        lo, hi = wilson_ci95(k, n)
        assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_mean_intervals_clipped_to_the_metric_range() -> None:
    n = 3
    per = {
        "coverage": np.array([0.0, 0.0, 0.01]),
        "reward": np.array([-5.0, 0.0, 5.0]),
        "steps": np.array([1.0, 1.0, 20.0]),
        "collisions": np.array([0.0, 0.0, 1.0]),
        "boundary_hits": np.array([0.0, 0.0, 2.0]),
        "depleted": np.zeros(n),
        "returned_home": np.ones(n),
        "world_idx": np.arange(n),
    }
    s = EvalResult(policy="p", episodes=n, seed=0, per_episode=per).summary()
    assert s["coverage_ci95"][0] == 0.0 and s["coverage_ci95"][1] <= 1.0
    for key in ("steps", "collisions", "boundary_hits"):
        assert s[f"{key}_ci95"][0] == 0.0
    assert s["reward_ci95"][0] < -5.0  # reward can be negative: not clipped
    assert s["depleted_ci95"][0] == 0.0 and s["returned_ci95"][1] == 1.0


def test_eval_table_prints_no_round_off(run_cli) -> None:
    r = run_cli("eval", "--baseline", "random", "--episodes", "3")
    assert r.code == 0, r.err
    assert "e-1" not in r.out and "e-0" not in r.out


def test_sweep_ray_backend_without_ray_says_how_to_install(run_cli, monkeypatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as when not installed
    err = _one_line_error(run_cli("sweep", "--backend", "ray", *SWEEP_TINY))
    assert "pip install 'lfscan_cli[ray]'" in err
