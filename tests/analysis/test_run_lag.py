"""One lag per flight: `run_lag` (what `lfscan fly` writes into summary.json) is `lfscan latency RUN`."""

from __future__ import annotations

import inspect
from dataclasses import fields
from pathlib import Path

import pytest

from lfscan_cli.analysis.latency import LatencyConfig
from lfscan_cli.analysis.propagation import PropagationConfig
from lfscan_cli.analysis.run_lag import lag_summary, run_lag, run_lag_summary
from lfscan_cli.logs.events import EventLog, read_events
from tests.logs.synth import write_run_folder


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("r") / "fly"
    write_run_folder(run, seed=5, steps=6)
    ev = read_events(run / "events.jsonl")
    t = sorted(e["t_unix_s"] for e in ev)
    with EventLog(run / "events.jsonl") as log:  # a mission window inside the flight
        log.log("mission_start", t_unix_s=t[0] + 2.0)
        log.log("mission_end", t_unix_s=t[-1] - 2.0)
    return run


def test_run_lag_is_what_lfscan_latency_run_prints(run_cli, run: Path) -> None:
    res = run_lag(run)
    d = run_cli("latency", run, "--json").json()
    assert d["latency_s"] == res.latency_s and d["ci95_s"] == list(res.ci95_s)
    assert d["verdict"] == res.verdict and d["config"] == res.to_dict()["config"]
    assert res.window_unix_s is not None and d["window_unix_s"] == list(res.window_unix_s)
    s = lag_summary(res)
    assert s["estimate_s"] == res.latency_s and s["verdict"] == res.verdict
    assert run_lag_summary(run)["estimate_s"] == res.latency_s


def test_run_lag_summary_says_why_instead_of_raising(tmp_path: Path) -> None:
    (tmp_path / "fly").mkdir()
    s = run_lag_summary(tmp_path / "fly")
    assert s["latency_s"] is None and s["why"]


def _cli_defaults() -> dict[str, object]:
    from lfscan_cli.cli.latency_cmd import latency

    return {p.name: p.default for p in inspect.signature(latency).parameters.values()}


def test_the_cli_defaults_are_the_one_latency_config() -> None:
    # `lfscan latency RUN` without options and run_lag must use the same settings.
    cli = _cli_defaults()
    names = {
        "resample_dt_s": "resample_dt",
        "min_shift_s": "min_shift",
        "max_shift_s": "max_shift",
        "shift_step_s": "shift_step",
        "refine": "refine",
        "horizontal_only": "horizontal",
        "max_gap_s": "max_gap",
        "min_compare_s": "min_compare",
        "bootstrap_n": "bootstrap",
        "bootstrap_block_s": "block",
        "bootstrap_seed": "seed",
        "flat_depth_min": "flat_depth",
        "flat_nmae_max": "flat_nmae",
        "flat_ci_width_max_s": "flat_ci",
    }
    cfg = LatencyConfig()
    assert {f.name for f in fields(LatencyConfig)} == set(names)
    for field_name, opt in names.items():
        assert cli[opt] == getattr(cfg, field_name), field_name
    p = PropagationConfig()
    assert cli["target_change"] == p.target_change_m and cli["act_speed"] == p.act_speed_m_s


def test_a_torn_last_events_line_is_a_warning_not_an_error(run_cli, tmp_path: Path) -> None:
    r = tmp_path / "fly"
    write_run_folder(r, seed=6, steps=4)
    with open(r / "events.jsonl", "ab") as f:
        f.write(b'{"t_unix_s": 1760000100.0, "kind": "follo')
    out = run_cli("latency", r, "--bootstrap", "50")
    assert out.code == 0, out.err
    assert "torn last line" in out.err
