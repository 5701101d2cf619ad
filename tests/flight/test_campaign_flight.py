"""Campaigns in flight: `lfscan fly --continue RUN` carries the measured map and the gas beams on.

Two real sorties on the embedded simulator (the small world of conftest.py, ~15-20 s each): the
second starts from the first's measured voxels, its beams.csv starts with every beam of the first
and goes on with its own, and `lfscan gas reconstruct` on it uses the whole campaign's beams.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.errors import ConfigError, FlightError
from lfscan_cli.flight.request import FlyRequest
from lfscan_cli.flight.runlog import read_events
from lfscan_cli.gas.beamsfile import read_beams
from lfscan_cli.gas.windfile import read_wind

# A vent in the small world (12 x 12 x 8 voxels of 3 m): wind from the south carries the plume north
# over where the greedy pair flies its first steps from launch seed 0 (north 25-32 m, east 1-8 m).
PLUME = """
[gas]
seed = 3

[[gas.sources]]
north_m = 8.0
east_m = 5.0
height_m = 10.0
rate_g_s = 2.0

[gas.wind]
speed_mps = 3.0
from_deg = {from_deg}
stability = "D"

[gas.sensor]
rate_hz = 10.0
"""


def _plume(tmp_path: Path, from_deg: float = 180.0) -> Path:
    p = tmp_path / f"plume-{from_deg:g}.toml"
    p.write_text(PLUME.format(from_deg=from_deg))
    return p


@pytest.mark.slow
def test_continue_carries_the_map_and_the_beams(run_cli, small_toml, tmp_path) -> None:
    plume = _plume(tmp_path)
    first, second = tmp_path / "s1", tmp_path / "s2"
    common = ("fly", "--sitl", "--baseline", "greedy", "--gas", plume, "--json")
    r = run_cli(*common, "--config", small_toml(steps=3), "--out", first)
    assert r.code == 0, r.err
    s1 = r.json()
    assert s1["gas"]["beams"] > 0 and "beams_carried" not in s1["gas"]
    b1 = read_beams(first)
    r = run_cli(*common, "--config", small_toml(steps=3), "--out", second, "--continue", first)
    assert r.code == 0, r.err
    s2 = r.json()
    # The map: every voxel of the first sortie is in the second's, and it measured more.
    with np.load(first / "coverage.npz") as z1, np.load(second / "coverage.npz") as z2:
        m1, m2 = z1["measured"], z2["measured"]
        np.testing.assert_array_equal(z2["measured_before"], m1 & ~z1["occupied"])
        assert int(z2["campaign_sortie"]) == 2 and "measured_before" not in z1
    assert np.all(m2[m1]) and m2.sum() > m1.sum() and s2["coverage"] > s1["coverage"]
    r = run_cli("plot", "coverage", second)  # the whole campaign's map, earlier sorties lighter
    assert r.code == 0 and (second / "coverage.png").stat().st_size > 10_000, r.err
    assert s2["continues"]["run_dir"] == str(first) and s2["campaign_sortie"] == 2
    assert s2["continues"]["beams"] == len(b1)
    # The beams: the first sortie's (as they were), then the second's (later in time).
    g = s2["gas"]
    b2 = read_beams(second)
    assert g["beams_carried"] == len(b1) and g["beams"] > 0
    assert g["campaign_beams"] == len(b2) == len(b1) + g["beams"]
    np.testing.assert_array_equal(b2.t_unix_s[: len(b1)], b1.t_unix_s)
    np.testing.assert_array_equal(b2.ppm_m[: len(b1)], b1.ppm_m)
    assert b2.t_unix_s[len(b1)] > b1.t_unix_s[-1]
    # Each sortie's beams were measured in flight: from arming to the disarm after landing.
    for run, b in ((first, b1), (second, b2.subset(np.arange(len(b2)) >= len(b1)))):
        ev = read_events(run / "events.jsonl")
        armed = min(e["t_unix_s"] for e in ev if e["kind"] == "armed")
        landed = max(e["t_unix_s"] for e in ev if e["kind"] == "landed")
        assert armed <= b.t_unix_s[0] and b.t_unix_s[-1] <= landed + 1.0
    assert s2["gas"]["on_ground"] > 0  # the sensor ran before take-off, and those samples were dropped
    assert json.loads((second / "summary.json").read_text())["gas"]["campaign_beams"] == len(b2)
    # The station's record goes on with the campaign: the first sortie's readings, then the second's,
    # covering every beam (so `gas flux` on the last run can follow the wind through all of them).
    w1, w2 = read_wind(first), read_wind(second)
    assert len(w2) > len(w1) >= 10 and g["wind_carried_from"] == str(first / "wind.csv")
    np.testing.assert_array_equal(w2.t_unix_s[: len(w1)], w1.t_unix_s)
    w2.check_spans(b2.t_unix_s)
    # The reconstruction of the last run reads the whole campaign's beams.
    r = run_cli("gas", "reconstruct", second, "--truth", plume, "--json")
    assert r.code == 0, r.err
    rec = r.json()
    assert rec["beams_used"] + rec.get("beams_outside", 0) + rec.get("beams_blocked", 0) == len(b2)
    # A third sortie with another plume would mix two truths in one beams file: refused before flying.
    with pytest.raises(FlightError, match="another plume"):
        FlyRequest(
            sitl=True, baseline="greedy", config_file=small_toml(steps=3), gas_file=_plume(tmp_path, 90.0),
            continue_run=second, out=tmp_path / "s3",
        ).resolve()  # fmt: skip
    assert not (tmp_path / "s3").exists()


def test_continue_needs_a_run_folder_other_than_out(tmp_path) -> None:
    with pytest.raises(ConfigError, match="no such run folder"):
        FlyRequest(sitl=True, baseline="greedy", continue_run=tmp_path / "nope").validate()
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(ConfigError, match="same folder"):
        FlyRequest(sitl=True, baseline="greedy", continue_run=run, out=run).validate()
    with pytest.raises(FlightError, match="no coverage.npz"):
        FlyRequest(sitl=True, baseline="greedy", continue_run=run).resolve()
