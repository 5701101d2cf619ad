"""`lfscan train` end to end on a tiny world: run folder, JSON summary, resume, Ctrl-C, eval and plot."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO_ROOT
from tests.rl.test_sweep import TINY_TOML


@pytest.fixture
def tiny_toml(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY_TOML)
    return p


def test_train_eval_plot_cli(run_cli, tiny_toml, tmp_path) -> None:
    run = tmp_path / "run"
    r = run_cli("train", "--config", tiny_toml, "--env-steps", "512", "--seed", "3", "--out", run, "--json")
    assert r.code == 0, r.err
    s = r.json()
    for key in (
        "run_dir",
        "episodes",
        "env_steps",
        "wall_s",
        "env_steps_per_s",
        "final_reward_mean",
        "final_coverage_mean",
    ):
        assert key in s
    assert s["env_steps"] == 512 and s["run_dir"] == str(run)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["seed"] == 3 and cfg["world"]["size_n_vox"] == 10
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["episode", "env_steps", "reward", "coverage", "length", "collisions", "returned"]
    assert len(rows) == s["episodes"] and [int(x["episode"]) for x in rows] == list(range(1, len(rows) + 1))
    assert (run / "policy" / "policy.safetensors").is_file() and (run / "checkpoint.safetensors").is_file()

    r = run_cli("eval", run / "policy", "--episodes", "6", "--json")
    assert r.code == 0, r.err
    assert r.json()["episodes"] == 6

    r = run_cli("plot", "training", run)
    assert r.code == 0, r.err
    assert (run / "training.png").is_file()

    # The same folder again is refused; --resume with a larger budget continues it.
    r = run_cli("train", "--config", tiny_toml, "--env-steps", "512", "--out", run)
    assert r.code == 1 and "--resume" in r.err
    r = run_cli("train", "--resume", run, "--env-steps", "1024", "--json")
    assert r.code == 0, r.err
    assert r.json()["env_steps"] == 1024
    r = run_cli("train", "--resume", run, "--lr", "0.1")
    assert r.code == 1 and "--lr" in r.err


def test_train_cli_overrides_and_errors(run_cli, tiny_toml, tmp_path) -> None:
    r = run_cli("train", "--config", tiny_toml, "--episodes", "5", "--env-steps", "5")
    assert r.code == 1 and "not both" in r.err
    r = run_cli("train", "--config", tmp_path / "missing.toml")
    assert r.code == 1 and "not found" in r.err
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo]\nlearning_rate = 0.1\n")
    r = run_cli("train", "--config", bad)
    assert r.code == 1 and "unknown key" in r.err
    r = run_cli("train", "--resume", tmp_path)
    assert r.code == 1 and "config.json" in r.err
    run = tmp_path / "r2"
    r = run_cli(
        "train",
        "--config",
        tiny_toml,
        "--episodes",
        "3",
        "--gamma",
        "0.95",
        "--lr",
        "3e-4",
        "--depth",
        "3",
        "--num-envs",
        "4",
        "--out",
        run,
        "--json",
    )
    assert r.code == 0, r.err
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["ppo"]["gamma"], cfg["ppo"]["lr"], cfg["network"]["depth"], cfg["train"]["num_envs"]) == (
        0.95,
        3e-4,
        3,
        4,
    )
    assert r.json()["episodes"] >= 3


@pytest.mark.slow
def test_ctrl_c_writes_checkpoint_and_exits_130(tiny_toml, tmp_path, run_cli) -> None:
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lfscan_cli",
            "train",
            "--config",
            str(tiny_toml),
            "--env-steps",
            "100000000",
            "--out",
            str(run),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        p = run / "metrics.csv"
        if p.exists() and len(p.read_text().splitlines()) > 20:
            break
        time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("training did not start")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    # The interrupted run can be evaluated as it stands, and the message says how.
    assert f"lfscan eval {run / 'policy'}" in err
    assert (run / "checkpoint.safetensors").is_file() and (run / "policy" / "policy.json").is_file()
    assert json.loads((run / "policy" / "policy.json").read_text())["trained"]["complete"] is False
    r = run_cli("eval", run / "policy", "--episodes", "3", "--json")
    assert r.code == 0, r.err
    with (run / "metrics.csv").open() as f:
        episodes = len(list(csv.DictReader(f)))
    r = run_cli("train", "--resume", run, "--env-steps", "4096", "--json")
    assert r.code == 0, r.err
    assert r.json()["episodes"] >= episodes and (run / "policy").is_dir()
