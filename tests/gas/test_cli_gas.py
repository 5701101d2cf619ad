"""`lfscan gas reconstruct | flux | ingest` and `lfscan plot gas`: outputs, files, one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.gas.beamsfile import BEAMS_COLUMNS, read_beams

REPO = Path(__file__).resolve().parents[2]
EX = REPO / "examples" / "gas"
WORLD = REPO / "examples" / "world.npz"


def _run(run_cli, *args):
    return run_cli(*[str(a) for a in args])


def test_reconstruct_json_fields_truth_and_field_file(run_cli, tmp_path):
    field = tmp_path / "field.npz"
    r = _run(
        run_cli,
        "gas",
        "reconstruct",
        EX / "beams.csv",
        "--world",
        WORLD,
        "--truth",
        REPO / "examples" / "plume.toml",
        "-o",
        field,
        "--json",
    )
    assert r.code == 0, r.err
    d = json.loads(r.out)
    for k in (
        "background_ppm",
        "peak_ppm",
        "peak_lla",
        "beams_used",
        "residual_rms_ppm_m",
        "rmse_ppm",
        "correlation",
        "mass_recovery",
    ):
        assert k in d
    assert d["background_ppm"] == pytest.approx(1.9, abs=0.05)
    assert d["correlation"] > 0.8
    assert field.is_file()
    p = _run(run_cli, "plot", "gas", field, "-o", tmp_path / "g.png")
    assert p.code == 0, p.err
    assert (tmp_path / "g.png").stat().st_size > 10_000


def test_reconstruct_model_based_says_so_and_fills_the_field_from_the_prior(run_cli, tmp_path):
    """`--model-based`: the fitted plume is the prior; the JSON says which field it is. ~6 s."""
    common = [
        "gas",
        "reconstruct",
        EX / "beams.csv",
        "--world",
        WORLD,
        "--truth",
        REPO / "examples" / "plume.toml",
    ]
    wind = ["--wind-speed-mps", "4", "--wind-from-deg", "270", "--stability", "D"]
    t = json.loads(_run(run_cli, *common, "--json").out)
    r = _run(run_cli, *common, "--model-based", *wind, "-o", tmp_path / "f.npz", "--json")
    assert r.code == 0, r.err
    m = json.loads(r.out)
    assert t["reconstruction"] == "tomographic" and m["reconstruction"] == "model-based"
    assert m["model_stability"] == "D" and m["model_emission_g_s"] > 0
    assert m["correlation"] > 0.5  # on this lawnmower flight the tomographic field is better (0.94 / 0.60)
    f = np.load(tmp_path / "f.npz")
    # The prior stands where no beam reaches: the model-based field is not 0 outside the support.
    assert f["excess_ppm"][~f["support"] & ~f["occupied"]].max() > 0.01
    for extra, needle in [(["--model-based"], "--wind-speed-mps"), (wind, "--model-based")]:
        b = _run(run_cli, "gas", "reconstruct", EX / "beams.csv", "--world", WORLD, *extra)
        assert b.code == 1 and needle in b.err and b.err.count("\n") == 1, b.err


def test_flux_json_and_bad_input(run_cli, tmp_path):
    r = _run(
        run_cli,
        "gas",
        "flux",
        EX / "beams.csv",
        "--world",
        WORLD,
        "--wind-speed-mps",
        "4",
        "--wind-from-deg",
        "270",
        "--stability",
        "D",
        "--json",
    )
    assert r.code == 0, r.err
    d = json.loads(r.out)
    assert d["method"] == "inversion"  # the default headline (--method auto: the share rule)
    assert d["emission_g_s"] == d["estimates"]["inversion"]["emission_g_s"]
    # examples/plume.toml: 1 g/s; one lawnmower sortie at 20-24 m sees only the lifted plume
    assert 0.5 < d["emission_g_s"] < 2.0
    assert d["estimates"]["inversion"]["emission_g_s"] == pytest.approx(1.0, rel=0.2)
    assert len(d["ci95_g_s"]) == 2 and len(d["source_lla"]) == 3
    # examples/plume.toml's wind is the one given: the fitted offset of its direction stays small
    assert abs(d["direction_offset_deg"]) < 3.0 and d["meander_deg"] >= 0.0
    assert set(d["estimates"]) == {"inversion", "mass_balance", "model_mass_balance"}
    # A release height given (a vent stack) is held by the fit.
    r = _run(
        run_cli, "gas", "flux", EX / "beams.csv", "--world", WORLD, "--wind-speed-mps", "4",
        "--wind-from-deg", "270", "--stability", "D", "--source-height-m", "1.5", "--json",
    )  # fmt: skip
    assert r.code == 0, r.err
    held = json.loads(r.out)
    assert held["source_height_m"] == pytest.approx(1.5, abs=1e-6) and held["source_height_given"]
    assert not d["source_height_given"]
    assert held["source_height_m"] != pytest.approx(d["source_height_m"], abs=0.01)
    bad = [
        (["--wind-speed-mps", "0", "--wind-from-deg", "270"], "wind"),
        (["--wind-speed-mps", "4", "--wind-from-deg", "270", "--stability", "Q"], "stability"),
        (["--wind-speed-mps", "4", "--wind-from-deg", "400"], "from_deg"),
        (["--wind-speed-mps", "4", "--wind-from-deg", "270", "--source-height-m", "-1"], "--source-height-m"),
    ]
    for extra, needle in bad:
        r = _run(run_cli, "gas", "flux", EX / "beams.csv", "--world", WORLD, *extra)
        assert r.code == 1 and needle in r.err and r.err.count("\n") == 1, r.err
        assert "Traceback" not in r.err


def test_bad_inputs_are_one_line(run_cli, tmp_path):
    not_beams = tmp_path / "x.csv"
    not_beams.write_text("a,b\n1,2\n")
    far = tmp_path / "far.csv"
    b = read_beams(EX / "beams.csv")
    lines = [",".join(BEAMS_COLUMNS)] + [
        f"{t},{la + 1.0},{lo},{al},{fla + 1.0},{flo},{fal},{v}"
        for t, (la, lo, al), (fla, flo, fal), v in zip(
            b.t_unix_s[:50], b.leader_lla[:50], b.follower_lla[:50], b.ppm_m[:50], strict=True
        )
    ]
    far.write_text("\n".join(lines) + "\n")
    flat = tmp_path / "flat.csv"
    L = np.linalg.norm(
        np.diff(np.stack([b.leader_lla, b.follower_lla]), axis=0)[0] * [111e3, 75e3, 1], axis=1
    )
    lines = [",".join(BEAMS_COLUMNS)] + [
        f"{t},{la},{lo},{al},{fla},{flo},{fal},{1.9 * ln:.3f}"
        for t, (la, lo, al), (fla, flo, fal), ln in zip(
            b.t_unix_s, b.leader_lla, b.follower_lla, L, strict=True
        )
    ]
    flat.write_text("\n".join(lines) + "\n")
    for args, needle in [
        (["gas", "reconstruct", not_beams, "--world", WORLD], "not a beams file"),
        (["gas", "reconstruct", far, "--world", WORLD], "outside the world"),
        (["gas", "reconstruct", flat, "--world", WORLD], "no beam passes through the plume"),
        (["gas", "reconstruct", tmp_path / "nope.csv", "--world", WORLD], "no such"),
        (["gas", "reconstruct", tmp_path, "--world", WORLD], "no beams.csv"),
        (["gas", "reconstruct", EX / "beams.csv"], "--world"),
        (
            ["gas", "flux", flat, "--world", WORLD, "--wind-speed-mps", "3", "--wind-from-deg", "0"],
            "no beam passes",
        ),
        (["plot", "gas", not_beams], "not a field file"),
        (
            ["gas", "reconstruct", EX / "beams.csv", "--world", WORLD, "--source-height-m", "8"],
            "go with --model-based",
        ),
    ]:
        r = _run(run_cli, *args)
        assert r.code == 1, (args, r.out)
        assert needle in r.err and r.err.count("\n") == 1 and "Traceback" not in r.err, (args, r.err)


def test_ingest_estimates_the_clock_offset_and_refuses_to_overwrite(run_cli, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(EX / "flight.tlog", run / "flight.tlog")
    r = _run(run_cli, "gas", "ingest", EX / "sensor.csv", run, "--json")
    assert r.code == 0, r.err
    d = json.loads(r.out)
    assert d["clock_offset_estimated"] and d["clock_offset_s"] == pytest.approx(2.5, abs=0.15)
    assert d["leader_sysid"] == 1 and d["follower_sysid"] == 2
    beams = read_beams(run / "beams.csv")
    assert len(beams) == d["beams"] > 1000
    again = _run(run_cli, "gas", "ingest", EX / "sensor.csv", run)
    assert again.code == 1 and "exists" in again.err
    given = _run(
        run_cli, "gas", "ingest", EX / "sensor.csv", run, "--clock-offset-s", "2.5", "--force", "--json"
    )
    assert given.code == 0 and json.loads(given.out)["clock_offset_s"] == 2.5
    bad = tmp_path / "s.csv"
    bad.write_text("time,value\n1,2\n")
    r = _run(run_cli, "gas", "ingest", bad, run, "-o", tmp_path / "o.csv")
    assert r.code == 1 and "t_unix_s and ppm_m" in r.err
    far = tmp_path / "far.csv"
    far.write_text("t_unix_s,ppm_m\n" + "".join(f"{1e9 + i * 0.1},{30 + i % 7}\n" for i in range(500)))
    r = _run(run_cli, "gas", "ingest", far, run, "-o", tmp_path / "o.csv")
    assert r.code == 1 and "clock-offset" in r.err


def test_a_run_folders_wind_record_is_used_and_gives_the_mean_wind(run_cli, tmp_path):
    """A run folder with the station's wind.csv (a flight with --gas writes one): `gas flux` and
    `gas reconstruct --model-based` follow it and take the mean wind from it when none is given."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(EX / "beams.csv", run / "beams.csv")
    shutil.copy(EX / "wind.csv", run / "wind.csv")
    r = _run(run_cli, "gas", "flux", run, "--world", WORLD, "--stability", "D", "--json")
    assert r.code == 0, r.err
    d = json.loads(r.out)
    assert d["wind_record"] == str(run / "wind.csv")
    # examples/plume.toml: 4 m/s from 270 deg, 1 g/s
    assert d["wind_speed_mps"] == pytest.approx(4.0, abs=0.2)
    assert d["wind_from_deg"] == pytest.approx(270.0, abs=3.0)
    # The example's 1,385 beams do not pin the source: with the record the fit's residual is lower 11 m
    # upwind at 2.0 g/s (rss 1,950) than at the truth (2,106 at the true 1 g/s), and its interval says so.
    lo, hi = d["ci95_g_s"]
    assert lo <= 1.0 <= hi
    r = _run(run_cli, "gas", "reconstruct", run, "--world", WORLD, "--model-based", "--json")
    assert r.code == 0, r.err
    d = json.loads(r.out)
    assert d["reconstruction"] == "model-based" and d["wind_record"] == str(run / "wind.csv")
    # Told to ignore it, the mean wind must be given; a beams file is not a wind record.
    for extra, needle in (
        (["--no-wind-file"], "give the mean wind"),
        (["--wind-file", EX / "beams.csv"], "not a wind file"),
        (["--wind-file", tmp_path / "none.csv"], "no such wind file"),
        (["--wind-file", EX / "wind.csv", "--no-wind-file"], "contradict"),
    ):
        r = _run(run_cli, "gas", "flux", run, "--world", WORLD, *extra)
        assert r.code == 1 and needle in r.err and r.err.count("\n") == 1, r.err
