"""`lfscan fly/orbit/rtl` refuse bad input before any link opens; logs and summaries say what they measured.

None of these fly: they check argument validation, run-folder hygiene, tlog stamping, the lag fields
of the summary and the progress lines, each in well under a second or two.
"""

from __future__ import annotations

import os
import signal
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.analysis.latency import LatencyConfig, estimate_latency
from lfscan_cli.flight.mission import FlightConfig, lag_fields
from lfscan_cli.flight.runlog import TlogWriter


def _one_line_error(r) -> None:
    assert r.code == 1, (r.out, r.err)
    assert len(r.err.strip().splitlines()) == 1 and r.err.startswith("lfscan: error:"), r.err


@pytest.fixture
def in_tmp(tmp_path, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("steps", ["0", "-1"])
def test_fly_refuses_non_positive_max_steps_before_starting(run_cli, in_tmp, steps) -> None:
    t0 = time.monotonic()
    r = run_cli("fly", "--sitl", "--baseline", "greedy", "--max-steps", steps)
    _one_line_error(r)
    assert "--max-steps" in r.err and time.monotonic() - t0 < 10
    assert not (in_tmp / "runs").exists()


def test_flight_config_validate_rejects_unusable_values() -> None:
    from lfscan_cli.errors import ConfigError

    for bad in (
        {"max_steps": 0},
        {"follower_rate_hz": 5.0},
        {"step_timeout_s": float("nan")},
        {"connect_timeout_s": -1.0},
        {"battery_reserve_frac": 1.5},
        {"link_loss_s": 5.0, "link_timeout_s": 1.0},
        {"follower_mode": "chase"},
    ):
        with pytest.raises(ConfigError):
            FlightConfig(**bad).validate()
    FlightConfig().validate()


def test_fly_out_is_a_file_and_non_executable_binary_are_one_line(run_cli, in_tmp) -> None:
    (in_tmp / "afile").write_text("x")
    _one_line_error(run_cli("fly", "--sitl", "--baseline", "greedy", "--out", in_tmp / "afile"))
    binary = in_tmp / "arducopter"
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o644)
    r = run_cli("fly", "--sitl", "--baseline", "greedy", "--sitl-binary", binary, "--out", in_tmp / "r")
    _one_line_error(r)
    assert "not executable" in r.err


def test_same_url_for_both_vehicles_is_refused_at_once(run_cli, in_tmp) -> None:
    url = "udpin://0.0.0.0:24555"
    for cmd in (
        ("fly", "--baseline", "greedy", "--yes", "--leader", url, "--follower", url),
        ("orbit", "--cw", "--yes", "--leader", url, "--follower", url),
        ("rtl", "--leader", url, "--follower", url),
        ("rtl", "--leader", "tcpout://127.0.0.1:5760", "--follower", "tcp://localhost:5760"),
    ):
        t0 = time.monotonic()
        r = run_cli(*cmd)
        _one_line_error(r)
        assert "same link" in r.err and time.monotonic() - t0 < 3, cmd
    assert not (in_tmp / "runs").exists()


def test_config_unknown_world_key_and_policy_conflicts_are_errors(run_cli, in_tmp) -> None:
    bad = in_tmp / "bad.toml"
    bad.write_text("[world]\nbogus_key = 1\n")
    for extra in (("--baseline", "greedy"), ()):
        r = run_cli("fly", "--sitl", "--config", bad, *extra, "--out", in_tmp / "r")
        _one_line_error(r)
        assert "bogus_key" in r.err
    conflict = in_tmp / "conflict.toml"
    conflict.write_text("[world]\nsize_n_vox = 7\n")
    r = run_cli("fly", "--sitl", "--config", conflict, "--out", in_tmp / "r")
    _one_line_error(r)
    assert "env.world.size_n_vox = 7" in r.err
    unknown_sim = in_tmp / "sim.toml"
    unknown_sim.write_text("[sim]\nspeeed_m_s = 3.0\n")
    _one_line_error(run_cli("fly", "--sitl", "--baseline", "greedy", "--config", unknown_sim))
    assert not (in_tmp / "r").exists() and not (in_tmp / "runs").exists()


def test_gas_observing_policy_without_gas_is_refused_before_take_off(run_cli, in_tmp) -> None:
    """policies/plume needs live gas features; without --gas there is no feed: one line, no vehicle, no run."""
    from lfscan_cli.flight.request import default_policy_dir

    plume = default_policy_dir().parent / "plume"
    t0 = time.monotonic()
    r = run_cli("fly", "--sitl", "--policy", plume, "--out", in_tmp / "r")
    _one_line_error(r)
    assert "observes gas" in r.err and "no live gas sensor feed" in r.err and "--gas" in r.err
    assert time.monotonic() - t0 < 10
    r = run_cli("fly", "--leader", "udpin://0.0.0.0:14590", "--follower", "udpin://0.0.0.0:14591",
                "--policy", plume, "--out", in_tmp / "r")  # fmt: skip
    _one_line_error(r)
    assert "no live gas sensor feed" in r.err
    assert not (in_tmp / "r").exists() and not (in_tmp / "runs").exists()


def test_plume_survey_without_the_wind_is_refused_before_take_off(run_cli, in_tmp) -> None:
    t0 = time.monotonic()
    r = run_cli("fly", "--sitl", "--baseline", "plume-survey", "--out", in_tmp / "r")
    _one_line_error(r)
    assert "needs the wind" in r.err and "--gas" in r.err and time.monotonic() - t0 < 10
    assert not (in_tmp / "r").exists() and not (in_tmp / "runs").exists()


def test_failed_connections_leave_no_run_folder(run_cli, in_tmp) -> None:
    from lfscan_cli.flight.commands import orbit

    ct = in_tmp / "ct.toml"
    ct.write_text("[flight]\nconnect_timeout_s = 0.5\n")
    r = run_cli(
        "fly", "--baseline", "greedy", "--yes", "--config", ct,
        "--leader", "udpin://127.0.0.1:24561", "--follower", "udpin://127.0.0.1:24562",
    )  # fmt: skip
    _one_line_error(r)
    r = run_cli(
        "rtl", "--connect-timeout-s", "0.5",
        "--leader", "udpin://127.0.0.1:24561", "--follower", "udpin://127.0.0.1:24562",
    )  # fmt: skip
    assert r.code == 1, r.err
    from lfscan_cli.errors import LfscanError

    with pytest.raises(LfscanError):
        orbit(
            "udpin://127.0.0.1:24561", "udpin://127.0.0.1:24562", direction=1, steps=1,
            run_dir=in_tmp / "runs" / "orbit-x", connect_timeout_s=0.5,
        )  # fmt: skip
    assert not (in_tmp / "runs").exists(), sorted(p.name for p in (in_tmp / "runs").rglob("*"))


def test_tlog_stamps_never_go_backwards(tmp_path) -> None:
    w = TlogWriter(tmp_path / "t.tlog")
    frame = b"\xfd\x00" + bytes(10)
    # A thread that read its clock first but takes the lock second writes an older stamp.
    w.write(frame, 1000.0002)
    w.write(frame, 1000.0000)

    def burst() -> None:
        for _ in range(500):
            w.write(frame)

    threads = [threading.Thread(target=burst) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    w.close()
    data = (tmp_path / "t.tlog").read_bytes()
    size = 8 + len(frame)
    stamps = [struct.unpack(">Q", data[i : i + 8])[0] for i in range(0, len(data), size)]
    assert len(stamps) == 2002
    assert all(b >= a for a, b in zip(stamps, stamps[1:], strict=False))


def _speeds(lag_s: float | None, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 40.0, 1 / 14)
    profile = np.clip(np.sin(t * 0.7) + 0.6 * np.sin(t * 1.9 + 1.0), 0, None) * 4.0
    lead = profile + rng.normal(0, 0.02, t.size)
    if lag_s is None:
        fol = rng.normal(0.0, 0.02, t.size) + 0.05  # hovering: no following visible
    else:
        fol = np.interp(t - lag_s, t, profile) + rng.normal(0, 0.02, t.size)
    return t, lead, t, fol


def test_lag_is_null_with_the_verdict_when_no_following_is_visible() -> None:
    cfg = LatencyConfig(min_compare_s=3.0, bootstrap_n=50)
    flat = estimate_latency(*_speeds(None), cfg)
    assert not flat.following
    d = lag_fields(flat, (0.0, 40.0))
    assert d["latency_s"] is None and d["ci95_s"] is None
    assert d["verdict"] == flat.verdict and d["following"] is False
    real = lag_fields(estimate_latency(*_speeds(0.8), cfg), (0.0, 40.0))
    assert real["following"] is True and real["latency_s"] == pytest.approx(0.8, abs=0.05)
    assert real["ci95_s"][0] <= real["latency_s"] <= real["ci95_s"][1]


def test_progress_lines_are_readable_and_pipes_get_warnings_only() -> None:
    from lfscan_cli.cli.fly_cmd import _event_line

    step = {
        "kind": "step",
        "step": 11,
        "action": "north",
        "coverage": 0.031,
        "new_voxels": 4,
        "budget": [1, 2],
    }
    assert _event_line(step, 40, terminal=True) == "step 12/40 north coverage 3.1% (+4 voxels)"
    assert _event_line(step, 40, terminal=False) is None
    lost = {"kind": "link_lost", "role": "follower", "sysid": 2, "silent_s": 2.1}
    for terminal in (True, False):
        line = _event_line(lost, 40, terminal=terminal)
        assert line is not None and line.startswith("warning: follower link lost") and "{" not in line
    assert _event_line({"kind": "follower_target", "north_m": 1.0}, 40, terminal=True) is None


def test_sigterm_sets_the_safe_stop_like_ctrl_c() -> None:
    from lfscan_cli.cli.fly_cmd import _safe_stop

    before = signal.getsignal(signal.SIGTERM)
    with _safe_stop() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(2.0), "SIGTERM did not request the safe return"
    assert signal.getsignal(signal.SIGTERM) == before
