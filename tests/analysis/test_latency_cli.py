"""`lfscan latency` and `lfscan logs` end to end: output, --json, and bad input as one line + exit 1."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.logs.synth import T0_UNIX_S, make_pair, write_bin, write_pair_tlog, write_run_folder


@pytest.fixture(scope="module")
def pair_tlog(tmp_path_factory) -> Path:
    return write_pair_tlog(tmp_path_factory.mktemp("p") / "pair.tlog", make_pair(11, 0.9, duration_s=45))


def test_latency_table_and_json(run_cli, pair_tlog: Path) -> None:
    r = run_cli("latency", pair_tlog, "--bootstrap", "50")
    assert r.code == 0, r.err
    assert "latency" in r.out and "0.90" in r.out and "update interval" in r.out
    r = run_cli(
        "latency", pair_tlog, "--json", "--bootstrap", "50", "--max-shift", "2", "--shift-step", "0.01"
    )
    assert r.code == 0, r.err
    d = r.json()
    assert abs(d["latency_s"] - 0.9) < 0.01 and d["following"] is True
    assert d["shifts_s"][-1] == pytest.approx(2.0) and len(d["shifts_s"]) == len(d["mae"]) == 201
    assert d["config"]["shift_step_s"] == 0.01


def test_latency_of_a_run_folder_shows_the_composition(run_cli, tmp_path: Path) -> None:
    run = tmp_path / "fly"
    write_run_folder(run, seed=3, steps=6, orbit_steps=(2, 4))
    r = run_cli("latency", run, "--bootstrap", "50")
    assert r.code == 0, r.err
    assert "lag composition" in r.out and "unexplained" in r.out and "command propagation" in r.out
    d = run_cli("latency", run, "--json", "--bootstrap", "50").json()
    assert d["propagation"]["follower_jumps"] == 2 and len(d["composition"]) == 4


def _bad_inputs(tmp: Path, pair_tlog: Path) -> dict[str, list[Path]]:
    empty = tmp / "empty.tlog"
    empty.write_bytes(b"")
    rnd = tmp / "random.bin"
    rnd.write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 50_000, dtype=np.uint8)))
    trunc = tmp / "trunc.tlog"
    trunc.write_bytes(pair_tlog.read_bytes()[:300])
    text = tmp / "notes.txt"
    text.write_text("leader and follower flew nicely today\n" * 20)
    p = make_pair(12, 0.5, duration_s=20)
    one = write_pair_tlog(tmp / "one.tlog", p, sysids=(1, 1))
    a = write_bin(tmp / "a.bin", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S)
    late = write_bin(tmp / "late.bin", p.follower_t + 3600, p.follower_vel, sysid=2, boot_unix_s=T0_UNIX_S)
    novel = tmp / "novel.tlog"
    from lfscan_cli.logs.tlog_writer import TlogWriter

    with TlogWriter(novel) as w:
        for i in range(50):
            for sid in (1, 2):
                w.send(T0_UNIX_S + i, w.mav(sid).heartbeat_encode(2, 3, 81, 4, 4), sid)
    return {
        "empty": [empty],
        "random": [rnd],
        "truncated": [trunc],
        "text": [text],
        "one vehicle": [one],
        "no overlap": [a, late],
        "no velocity": [novel],
        "missing": [tmp / "nope.tlog"],
        "three logs": [a, a, a],
    }


def test_bad_input_is_one_line_and_exit_1(run_cli, tmp_path: Path, pair_tlog: Path) -> None:
    for what, paths in _bad_inputs(tmp_path, pair_tlog).items():
        r = run_cli("latency", *paths)
        assert r.code == 1, (what, r.out, r.err)
        lines = r.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("lfscan: error:"), (what, r.err)
        assert "Traceback" not in r.err and "internal error" not in r.err, (what, r.err)


def test_bad_options_are_one_line(run_cli, pair_tlog: Path) -> None:
    for args in (["--source", "foo"], ["--max-shift", "-1"], ["--shift-step", "0"], ["--source", "xkf1"]):
        r = run_cli("latency", pair_tlog, *args)
        assert r.code == 1 and len(r.err.strip().splitlines()) == 1, (args, r.err)


def test_logs_command(run_cli, pair_tlog: Path, tmp_path: Path) -> None:
    p = make_pair(13, 0.5, duration_s=20)
    b = write_bin(tmp_path / "v.bin", p.leader_t, p.leader_vel, sysid=4, boot_unix_s=T0_UNIX_S - 9)
    r = run_cli("logs", pair_tlog, b)
    assert r.code == 0, r.err
    assert "GLOBAL_POSITION_INT" in r.out and "XKF1" in r.out and "quadrotor" in r.out
    d = run_cli("logs", pair_tlog, b, "--json").json()["logs"]
    t, bb = d
    assert t["format"] == "tlog" and {v["sysid"] for v in t["vehicles"]} == {1, 2}
    gpi = [m for m in t["messages"] if m["name"] == "GLOBAL_POSITION_INT"]
    assert len(gpi) == 2 and all(m["rate_hz"] == pytest.approx(14, rel=0.03) for m in gpi)
    assert bb["format"] == "bin" and bb["vehicles"][0]["sysid"] == 4 and bb["clock"] == "gps"
    assert bb["duration_s"] == pytest.approx(29, abs=0.5)  # PARM/MSG at boot (T0 - 9 s) .. last XKF1
    r = run_cli("logs", tmp_path / "missing.bin")
    assert r.code == 1 and len(r.err.strip().splitlines()) == 1


def test_logs_of_real_logs(run_cli, real_logs: Path) -> None:
    files = sorted(real_logs.glob("*.BIN")) + sorted(real_logs.glob("*.tlog"))
    d = run_cli("logs", *files, "--json")
    assert d.code == 0, d.err
    logs = d.json()["logs"]
    assert len(logs) == 4
    by = {Path(x["path"]).name: x for x in logs}
    assert by["uavlogviewer_vtol.tlog"]["vehicles"][0]["type"] == "fixed wing"
    assert by["macs_uavcybersim_s2_00000019.BIN"]["vehicles"][0]["sysid"] == 2
    assert all(x["damage"]["damaged_bytes"] == 0 for x in logs)


def test_cli_defaults_are_the_library_defaults(run_cli, pair_tlog: Path) -> None:
    from dataclasses import asdict

    from lfscan_cli.analysis.latency import LatencyConfig

    d = run_cli("latency", pair_tlog, "--json").json()
    assert d["config"] == asdict(LatencyConfig())


def test_logs_rates_of_real_logs_are_physical(run_cli, real_logs: Path) -> None:
    # FMT/FMTU/UNIT/MULT records come in a burst at start-up: no 70 kHz "rate" for them.
    d = run_cli("logs", real_logs / "flightcoach_real_pilot_0004.BIN", "--json")
    assert d.code == 0, d.err
    rates = {m["name"]: m["rate_hz"] for m in d.json()["logs"][0]["messages"]}
    assert rates["MULT"] is None and rates["UNIT"] is None and rates["FMTU"] is None
    assert rates["XKF1"] == pytest.approx(23.9, abs=0.2)  # 25 Hz nominal, as the README of the logs says
    assert all(r is None or r < 1000 for r in rates.values())


def test_latency_option_errors_are_one_line(run_cli, pair_tlog: Path, tmp_path: Path) -> None:
    for opts in (
        ("--resample-dt", "nan"),
        ("--resample-dt", "1e9"),
        ("--flat-depth", "nan"),
        ("--seed", "-1"),
        ("--bootstrap", "100000000"),
        ("--target-change", "-1"),
        ("--events", str(tmp_path / "missing.jsonl")),
    ):
        r = run_cli("latency", pair_tlog, *opts)
        assert r.code == 1, opts
        assert r.err.startswith("lfscan: error:") and "internal" not in r.err, (opts, r.err)
        assert len(r.err.strip().splitlines()) == 1, opts


def test_many_bootstrap_replicates_run_in_chunks(pair_tlog: Path) -> None:
    from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs

    res = latency_from_logs([pair_tlog], config=LatencyConfig(bootstrap_n=1200))
    lo, hi = res.ci95_s
    assert lo <= res.latency_s <= hi and hi - lo < 0.05


def test_pair_messages_name_the_real_problem(run_cli, pair_tlog: Path, tmp_path: Path) -> None:
    junk = tmp_path / "junk.bin"
    junk.write_bytes(np.random.default_rng(1).bytes(4000))
    r = run_cli("latency", junk)
    assert r.code == 1 and "neither a MAVLink tlog nor a DataFlash" in r.err, r.err
    r = run_cli("latency", pair_tlog, "--leader-sysid", "9")
    assert r.code == 1 and "sysid 9" in r.err, r.err


def test_run_folder_compares_the_mission_only(run_cli, tmp_path: Path) -> None:
    # lfscan fly's summary measures the lag over mission_start..mission_end; lfscan latency on the
    # same folder must compare the same window (take-off and landing are not formation flight).
    import json

    run = tmp_path / "fly"
    write_run_folder(run, seed=3, steps=10)
    with (run / "events.jsonl").open("a") as f:
        f.write(json.dumps({"t_unix_s": T0_UNIX_S + 6.0, "kind": "mission_start"}) + "\n")
        f.write(
            json.dumps({"t_unix_s": T0_UNIX_S + 40.0, "kind": "mission_end", "reason": "max_steps"}) + "\n"
        )
    d = run_cli("latency", run, "--json", "--bootstrap", "50").json()
    assert d["window_unix_s"] == [T0_UNIX_S + 6.0, T0_UNIX_S + 40.0]
    assert d["overlap_s"] <= 34.0 + 0.1
    w = run_cli("latency", run, "--json", "--bootstrap", "50", "--whole-flight").json()
    assert w["window_unix_s"] is None and w["overlap_s"] > 45.0


def test_logs_names_a_ground_station_plainly(run_cli, tmp_path: Path) -> None:
    from lfscan_cli.logs.tlog_writer import TlogWriter

    p = tmp_path / "gcs.tlog"
    with TlogWriter(p) as w:
        for k in range(3):
            w.send(T0_UNIX_S + k, w.mav(255, 190).heartbeat_encode(6, 8, 0, 0, 4), 255, 190)
    r = run_cli("logs", p)
    assert r.code == 0, r.err
    assert "sysid 255 GCS (no autopilot)" in r.out and "invalid" not in r.out


def test_wrong_source_and_no_overlap_messages_help(run_cli, pair_tlog: Path, real_logs: Path) -> None:
    r = run_cli("latency", pair_tlog, "--source", "lpn")
    assert r.code == 1 and "use --source gpi" in r.err, r.err
    r = run_cli(
        "latency", real_logs / "uavlogviewer_vtol.tlog", real_logs / "macs_uavcybersim_s1_00000020.BIN"
    )
    assert r.code == 1 and "2018-08-08 14:06:01" in r.err and "2025-03-04" in r.err, r.err


def test_logs_counts_ekf_cores_as_instances(run_cli, tmp_path: Path) -> None:
    p = make_pair(5, 0.5, duration_s=20, rate_hz=10.0)
    b = write_bin(tmp_path / "two_cores.bin", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S - 50)
    d = run_cli("logs", b, "--json")
    assert d.code == 0, d.err
    x = {m["name"]: m for m in d.json()["logs"][0]["messages"]}["XKF1"]
    assert x["instances"] == 2 and x["rate_hz"] / 2 == pytest.approx(10.0, rel=0.05)
    r = run_cli("logs", b)
    assert "instances" in r.out and "Hz each" in r.out
