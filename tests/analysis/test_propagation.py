"""Command propagation and the lag composition from a flight run folder (events.jsonl + flight.tlog)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs
from lfscan_cli.analysis.propagation import compose
from lfscan_cli.errors import LogFormatError
from lfscan_cli.logs.events import read_events
from tests.logs.synth import write_run_folder

FAST = LatencyConfig(bootstrap_n=100)


@pytest.fixture(scope="module")
def run_with_orbits(tmp_path_factory) -> tuple[Path, object]:
    run = tmp_path_factory.mktemp("run") / "fly-1"
    truth = write_run_folder(run, seed=1, steps=10, orbit_steps=(3, 6, 9))
    return run, truth


def test_run_folder_gives_propagation_and_composition(run_with_orbits) -> None:
    run, truth = run_with_orbits
    r = latency_from_logs([run], config=FAST)
    assert (r.leader_sysid, r.follower_sysid) == (1, 2)  # from the events, not guessed
    p = r.propagation
    # sample -> send is exact: it is in the events
    ev = [e for e in read_events(run / "events.jsonl") if e["kind"] == "follower_target"]
    s2s = np.median([e["t_unix_s"] - e["leader_sample_t_unix_s"] for e in ev])
    assert p["sample_to_send"]["median_s"] == pytest.approx(s2s, abs=1e-9)
    assert p["command_to_act"]["source"] == "follower target jumps" and p["follower_jumps"] == 3
    assert p["command_to_act"]["median_s"] == pytest.approx(truth.send_to_act_s, abs=0.02)
    assert p["propagation_s"] == pytest.approx(s2s + truth.send_to_act_s, abs=0.02)
    assert p["leader_reaction"]["median_s"] == pytest.approx(truth.send_to_act_s, abs=0.02)
    comp = {c["part"]: c["seconds"] for c in r.composition}
    total = comp["total lag (speed-shift estimate)"]
    assert total == pytest.approx(r.latency_s)
    parts = (
        comp["command propagation"] + comp["position update interval (leader, median)"] + comp["unexplained"]
    )
    assert parts == pytest.approx(total)
    assert comp["position update interval (leader, median)"] == pytest.approx(1 / 14, rel=0.05)
    assert 0.3 < r.latency_s < 2.0 and r.following


def test_without_follower_jumps_the_leader_steps_stand_in(tmp_path: Path) -> None:
    run = tmp_path / "fly-2"
    truth = write_run_folder(run, seed=2, steps=6)
    r = latency_from_logs([run], config=FAST)
    c2a = r.propagation["command_to_act"]
    assert c2a["source"].startswith("leader step commands")
    assert c2a["median_s"] == pytest.approx(truth.send_to_act_s, abs=0.02)


def test_compose_arithmetic() -> None:
    rows = compose(1.3, 0.07, 0.07)
    assert [r["seconds"] for r in rows] == pytest.approx([1.3, 0.07, 0.07, 1.16])
    assert rows[-1]["share"] == pytest.approx(1.16 / 1.3)
    rows = compose(1.0, float("nan"), 0.1)
    assert rows[-1]["seconds"] == pytest.approx(0.9)


def test_bad_events_line_is_a_log_format_error(tmp_path: Path) -> None:
    p = tmp_path / "events.jsonl"
    p.write_text(json.dumps({"t_unix_s": 1, "kind": "x"}) + "\n{not json\n")
    with pytest.raises(LogFormatError, match=":2:"):
        read_events(p)


def test_resent_leader_targets_are_one_step(tmp_path: Path) -> None:
    run = tmp_path / "fly-3"
    write_run_folder(run, seed=4, steps=5)
    ev = read_events(run / "events.jsonl")
    resent = []
    for e in ev:
        resent.append(e)
        if e["kind"] == "leader_target":
            resent.append({**e, "t_unix_s": e["t_unix_s"] + 1.5})  # the mission's resend of a target
    resent.sort(key=lambda e: e["t_unix_s"])
    (run / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in resent))
    r = latency_from_logs([run], config=FAST)
    assert r.propagation["steps_total"] == 5


def test_damaged_event_fields_are_left_out_not_a_crash(tmp_path: Path, run_cli) -> None:
    # Found by the fuzz suite: a follower_target whose leader_sample_t_unix_s is "" (ValueError), and
    # sysids that are text, NaN-like or huge.
    run = tmp_path / "fly"
    write_run_folder(run, seed=8, steps=4)
    lines = (run / "events.jsonl").read_text().splitlines()
    out = []
    for i, line in enumerate(lines):
        e = json.loads(line)
        if e["kind"] == "follower_target" and i % 3 == 0:
            e["leader_sample_t_unix_s"] = ""
            e["north_m"] = "x"
        if e["kind"] == "leader_target" and i % 2 == 0:
            e["sysid"] = 1e308 if i % 4 == 0 else ""
        out.append(json.dumps(e))
    (run / "events.jsonl").write_text("\n".join(out) + "\n")
    r = run_cli("latency", run, "--json", "--bootstrap", "20")
    assert r.code == 0, r.err
    assert r.json()["propagation"] is not None
