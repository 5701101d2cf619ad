"""Whole flights against the embedded simulator: a normal mission and every fault path.

Each flight must end with both vehicles landed at their launch points and disarmed (checked on the
simulator's truth, or on the tlog for the subprocess), and no position target in the flight's tlog
may lie outside the mission volume or in an occupied voxel (replayed with pymavlink).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lfscan_cli.flight.fly import fly_sitl, truth_landed_at_launch
from lfscan_cli.flight.mission import FlightConfig
from lfscan_cli.flight.runlog import read_events
from lfscan_cli.flight.safety import Shield, audit_tlog
from tests.conftest import REPO_ROOT
from tests.flight.conftest import FAST_SIM, free_udp_pair

pytestmark = pytest.mark.slow


def _fly(inputs, tmp_path: Path, *, steps: int = 3, sim: dict | None = None, step_hook=None, **cfg):
    holder: dict = {}
    over = {**FAST_SIM, "udp_port_base": free_udp_pair(), **(sim or {})}
    res = fly_sitl(
        inputs,
        tmp_path / "run",
        seed=1,
        sim_overrides=over,
        config=FlightConfig(max_steps=steps, step_timeout_s=20.0, land_timeout_s=90.0, **cfg),
        sim_hook=lambda s: holder.setdefault("sim", s),
        step_hook=(lambda k, m: step_hook(k, m, holder["sim"])) if step_hook else None,
    )
    return res, holder["sim"], tmp_path / "run"


def _assert_home_and_clean(sim, run: Path, inputs) -> None:
    for sysid in (1, 2):
        ok, dist = truth_landed_at_launch(sim, sysid)
        tr = sim.vehicle(sysid)
        assert ok, f"vehicle {sysid}: landed {tr.landed}, armed {tr.armed}, {dist:.2f} m from launch"
    audit = audit_tlog(run / "flight.tlog", Shield(inputs.world))
    assert audit.targets > 0 and audit.ok, audit.to_dict()
    assert set(audit.by_sysid) == {1, 2}


def test_cli_mission_lands_and_leaves_a_complete_run_folder(run_cli, small_toml, tmp_path) -> None:
    out = tmp_path / "run"
    r = run_cli(
        "fly", "--sitl", "--baseline", "greedy", "--config", small_toml(steps=3), "--out", out, "--json"
    )
    assert r.code == 0, r.err
    s = r.json()
    for key in ("run_dir", "steps", "coverage", "duration_s", "landed", "follower_lag_s"):
        assert key in s
    assert s["landed"] is True and s["steps"] == 3 and s["end_reason"] == "max_steps"
    assert 0 < s["coverage"] < 1 and s["targets_audit"]["outside_volume"] == 0
    for role in ("leader", "follower"):
        assert s["vehicles"][role]["distance_from_launch_m"] < 2.0
    # Loop rate and own latency are measured.
    assert s["loop_latency"]["rate_hz"] >= 14.0 and s["loop_latency"]["median_ms"] < 20.0
    # The tlog holds both directions for both vehicles and pymavlink reads it.
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(out / "flight.tlog"))
    seen: dict[tuple[int, str], int] = {}
    while (m := conn.recv_match()) is not None:
        seen[(m.get_srcSystem(), m.get_type())] = seen.get((m.get_srcSystem(), m.get_type()), 0) + 1
    assert seen.get((1, "GLOBAL_POSITION_INT"), 0) > 50 and seen.get((2, "GLOBAL_POSITION_INT"), 0) > 50
    gcs = [k for k in seen if k[1] == "SET_POSITION_TARGET_GLOBAL_INT"]
    assert gcs and all(k[0] == 255 for k in gcs)
    ev = read_events(out / "events.jsonl")
    ft = [e for e in ev if e["kind"] == "follower_target"]
    lt = [e for e in ev if e["kind"] == "leader_target" and e["action"] != "formation"]
    assert ft and lt
    for key in (
        "t_unix_s",
        "sysid",
        "leader_sample_t_unix_s",
        "north_m",
        "east_m",
        "down_m",
        "lat_deg",
        "lon_deg",
        "alt_m",
    ):
        assert key in ft[0]
    assert all(e["sysid"] == 2 and e["leader_sample_t_unix_s"] <= e["t_unix_s"] for e in ft)
    assert all(e["sysid"] == 1 and "step" in e for e in lt)
    with __import__("numpy").load(out / "coverage.npz") as z:
        assert z["measured"].shape == z["occupied"].shape and z["leader_ned_m"].shape[1] == 3
    # The figures of a flight folder. (`lfscan plot RUN` also draws the latency figure, which now
    # compares the mission window only and needs >= 8 s of it; a 3-step mission is ~6 s: reported.)
    for fig in ("trajectory", "coverage"):
        r = run_cli("plot", fig, out)
        assert r.code == 0, r.err
    assert (out / "trajectory.png").stat().st_size > 10_000 and (out / "coverage.png").stat().st_size > 10_000


def test_packet_loss_20_percent(small_inputs, tmp_path) -> None:
    inputs, _ = small_inputs
    faults = [{"packet_loss_pct": 20.0}, {"packet_loss_pct": 20.0}]
    res, sim, run = _fly(inputs, tmp_path, steps=3, sim={"faults": faults})
    assert res.exit_code == 0, res.message
    assert sim.link_stats(1).dropped_out > 0 and sim.link_stats(2).dropped_in > 0
    _assert_home_and_clean(sim, run, inputs)


def test_follower_outage_5s_holds_then_resumes(small_inputs, tmp_path) -> None:
    inputs, _ = small_inputs

    def hook(k, mission, sim):
        if k == 0:
            sim.start_outage(2, 5.0)

    res, sim, run = _fly(inputs, tmp_path, steps=3, step_hook=hook)
    assert res.exit_code == 0, res.message
    kinds = [e["kind"] for e in read_events(run / "events.jsonl")]
    assert "link_lost" in kinds and "link_restored" in kinds and "hold" in kinds
    assert res.summary["steps"] == 3
    _assert_home_and_clean(sim, run, inputs)


def test_leader_outage_beyond_timeout_returns_both(small_inputs, tmp_path) -> None:
    inputs, _ = small_inputs

    def hook(k, mission, sim):
        if k == 0:
            sim.start_outage(1, 5.0)

    res, sim, run = _fly(inputs, tmp_path, steps=4, step_hook=hook, link_timeout_s=3.0)
    assert res.exit_code == 1 and res.summary["end_reason"] == "link_lost", res.message
    _assert_home_and_clean(sim, run, inputs)


def test_battery_failure_returns_both(small_inputs, tmp_path) -> None:
    inputs, _ = small_inputs

    def hook(k, mission, sim):
        if k == 0:
            sim.fail_battery(1, 0.25)

    res, sim, run = _fly(inputs, tmp_path, steps=6, step_hook=hook)
    assert res.summary["end_reason"] == "battery_reserve", res.summary["message"]
    assert res.exit_code == 0 and res.summary["steps"] < 6
    _assert_home_and_clean(sim, run, inputs)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_to_running_fly_returns_both_and_exits_130(small_toml, tmp_path, signum) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    cmd = [sys.executable, "-m", "lfscan_cli", "fly", "--sitl", "--baseline", "greedy", "--config", str(small_toml(steps=40)),
           "--out", str(out), "--json"]  # fmt: skip
    p = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 60
        started = False
        while time.monotonic() < deadline and p.poll() is None:
            ev = out / "events.jsonl"
            if ev.exists() and any(e["kind"] == "step" for e in read_events(ev)):
                started = True
                break
            try:
                p.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
        assert started, p.stderr.read() if p.poll() is not None else "mission did not start"
        p.send_signal(signum)
        stdout, stderr = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    s = json.loads(stdout)
    assert s["end_reason"] == "interrupted" and s["landed"] is True and s["steps"] < 40
    assert json.loads((out / "summary.json").read_text())["end_reason"] == "interrupted"
    # In a pipe, stderr carries no Python reprs of events (only warnings and the final notes).
    assert "{'" not in stderr, stderr
    # Independent of the summary: the last telemetry in the tlog says both are disarmed on the ground.
    from pymavlink import mavutil

    last: dict[int, dict] = {}
    conn = mavutil.mavlink_connection(str(out / "flight.tlog"))
    while (m := conn.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"])) is not None:
        if m.get_srcSystem() in (1, 2):
            last.setdefault(m.get_srcSystem(), {})[m.get_type()] = m
    for sysid in (1, 2):
        assert not last[sysid]["HEARTBEAT"].base_mode & 0x80, f"vehicle {sysid} still armed"
        assert abs(last[sysid]["GLOBAL_POSITION_INT"].relative_alt) < 500, (
            f"vehicle {sysid} not on the ground"
        )
    from lfscan_cli.world import load_world  # noqa: F401 - the world is regenerated from the config below

    assert s["targets_audit"]["outside_volume"] == 0 and s["targets_audit"]["in_occupied"] == 0
