"""Training at a user's budget: the stop, the health logs, checkpoints and policies on the way, presets."""

from __future__ import annotations

import csv
import dataclasses
import errno
import json
from pathlib import Path

import pytest
import torch

from lfscan_cli.errors import TrainError
from lfscan_cli.rl import checkpoint as ckpt
from lfscan_cli.rl.run import load_train_config, run_training
from lfscan_cli.rl.train_log import UPDATE_COLUMNS
from tests.conftest import REPO_ROOT
from tests.rl.conftest import tiny_train_config


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _with(cfg, **train):
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **train))


def test_a_step_budget_stops_at_the_step(tmp_path) -> None:
    # 16 envs x 32 steps = 512 per rollout; 700 is not a multiple: the second rollout is cut.
    cfg = tiny_train_config(env_steps=700)
    r = run_training(cfg, tmp_path / "run")
    assert r.env_steps == 704 and r.updates == 2  # the first batch step at or past 700
    ups = _rows(tmp_path / "run" / "updates.csv")
    assert [int(u["rollout_steps"]) for u in ups] == [32, 12]


def test_an_episode_budget_ends_within_a_batch_of_it(tmp_path) -> None:
    cfg = _with(tiny_train_config(), env_steps=None, episodes=30)
    r = run_training(cfg, tmp_path / "run")
    assert 30 <= r.episodes < 30 + cfg.train.num_envs
    rows = _rows(tmp_path / "run" / "metrics.csv")
    assert len(rows) == r.episodes
    # Each episode carries the env step it ended at (not the end of its rollout), non-decreasing.
    steps = [int(x["env_steps"]) for x in rows]
    assert steps == sorted(steps) and steps[-1] == r.env_steps and len(set(steps)) > 2


def test_health_of_every_update_in_csv_and_tensorboard(tmp_path) -> None:
    run = tmp_path / "run"
    r = run_training(tiny_train_config(env_steps=2048), run)
    ups = _rows(run / "updates.csv")
    assert list(ups[0]) == list(UPDATE_COLUMNS) and len(ups) == r.updates == 4
    for u in ups:
        assert float(u["approx_kl"]) >= 0 and 0 <= float(u["clipfrac"]) <= 1
        assert float(u["entropy"]) > 0 and float(u["value_loss"]) >= 0
        assert float(u["explained_variance"]) <= 1 and float(u["learning_rate"]) > 0
        assert int(u["epochs"]) == 2
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("losses/approx_kl", "losses/clipfrac", "losses/explained_variance", "charts/SPS"):
        assert tag in tags
    assert [e.step for e in acc.Scalars("losses/approx_kl")] == [int(u["env_steps"]) for u in ups]
    # One kind of line end in the CSV files (issue 13 section 4).
    for name in ("metrics.csv", "updates.csv"):
        assert b"\r" not in (run / name).read_bytes()


def test_target_kl_stops_the_epochs_early(tmp_path) -> None:
    cfg = tiny_train_config(env_steps=1024, lr=0.05, target_kl=1e-6)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, update_epochs=4))
    run_training(cfg, tmp_path / "run")
    assert {int(u["epochs"]) for u in _rows(tmp_path / "run" / "updates.csv")} == {1}


def test_first_checkpoint_and_policy_after_the_first_update(tmp_path) -> None:
    run = tmp_path / "run"
    cfg = _with(tiny_train_config(env_steps=10**6), checkpoint_every_s=1e6)
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] > 1  # after exactly one update

    r = run_training(cfg, run, should_stop=stop)
    assert r.interrupted and r.updates == 1
    meta = json.loads((run / "policy" / "policy.json").read_text())
    assert meta["trained"]["complete"] is False and meta["trained"]["updates"] == 1
    assert (run / ckpt.CHECKPOINT_NAME).is_file()


def test_a_run_stopped_before_its_first_checkpoint_restarts_on_resume(tmp_path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    cfg = tiny_train_config(env_steps=512)
    (run / "config.json").write_text("{}")  # what a run killed while building its env leaves
    r = run_training(cfg, run, resume=True)
    assert r.env_steps == 512 and (run / "policy").is_dir()


def test_disk_full_is_one_train_error_and_the_checkpoint_survives(tmp_path, monkeypatch) -> None:
    run = tmp_path / "run"
    cfg = _with(tiny_train_config(env_steps=4096), checkpoint_every_s=0.0)
    real = ckpt.atomic_write_bytes
    calls = {"n": 0}

    def full(path, data):
        calls["n"] += 1
        if calls["n"] >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(ckpt, "atomic_write_bytes", full)
    with pytest.raises(TrainError, match="No space left on device") as e:
        run_training(cfg, run)
    assert "intact" in str(e.value) and "\n" not in str(e.value)
    model = torch.nn.Linear(1, 1)
    with pytest.raises(TrainError):  # readable, and for another network: refused cleanly
        ckpt.load_checkpoint(run / ckpt.CHECKPOINT_NAME, model, torch.optim.Adam(model.parameters()), None)


def test_fast_preset_is_the_shipped_recipe() -> None:
    fast = load_train_config(None, "fast")
    shipped = load_train_config(REPO_ROOT / "policies" / "default" / "train.toml")
    assert fast == shipped
    paper = load_train_config(None, "paper")
    assert paper.ppo.lr == 1e-4 and not paper.ppo.lr_anneal and paper.env.world_pool_size == 64


def test_progress_status_fits_the_bar_and_ctrl_c_names_both_ways_on() -> None:
    from lfscan_cli.rl.ppo import Progress, TrainResult
    from lfscan_cli.rl.run import interrupted_message, progress_status

    p = Progress(
        episodes=123_456,
        env_steps=98_765_432,
        reward_mean=-12345.6,
        coverage_mean=0.0812,
        env_steps_per_s=123_456.0,
    )
    assert len(progress_status(p)) <= 24  # the bar's other columns take the rest of 80
    r = TrainResult(
        model=None,
        episodes=40,
        env_steps=4096,
        updates=2,
        wall_s=1.0,
        env_steps_per_s=1.0,
        final_reward_mean=0.0,
        final_coverage_mean=0.0,
        interrupted=True,
    )  # type: ignore[arg-type]
    msg = interrupted_message(r, Path("runs/x"))
    assert "lfscan eval runs/x/policy" in msg and "lfscan train --resume runs/x" in msg


def test_eval_reports_progress_per_episode() -> None:
    from lfscan_cli.rl.evaluate import evaluate
    from lfscan_cli.rl.policy import make_baseline
    from tests.rl.conftest import tiny_env_config

    cfg = tiny_env_config()
    seen: list[int] = []
    evaluate(
        make_baseline("random", cfg), cfg, episodes=6, batch=3, on_progress=seen.append
    )  # ends at random steps
    assert seen == sorted(seen) and seen[-1] == 6 and len(set(seen)) > 2
