"""`wind.csv`: a met station's record - round trip, refusals, circular means and the smoothed wander."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.errors import GasError
from lfscan_cli.gas.config import GasConfig, TurbulenceConfig, WindConfig
from lfscan_cli.gas.plume import Plume
from lfscan_cli.gas.windfile import WindRecord, WindWriter, read_wind, simulated_station, write_wind


def test_round_trip_torn_line_and_sorting(tmp_path):
    p = tmp_path / "wind.csv"
    w = WindWriter(p)
    for t, d, v in ((12.0, 10.0, 3.0), (10.0, 350.0, 4.0), (11.0, 0.5, 5.0)):
        w.write(t, d, v)
    w.close()
    with p.open("a") as f:
        f.write("13.0,12")  # a flight cut off mid-line
    r = read_wind(p)
    np.testing.assert_allclose(r.t_unix_s, [10.0, 11.0, 12.0])
    np.testing.assert_allclose(r.from_deg, [350.0, 0.5, 10.0])
    # The circular mean across north, not the arithmetic 120 deg.
    assert r.mean_from_deg() == pytest.approx(0.17, abs=0.05)
    assert r.mean_speed_mps(10.5, 12.0) == pytest.approx(4.0)
    q = write_wind(tmp_path / "w2.csv", r)
    np.testing.assert_allclose(read_wind(q).from_deg, r.from_deg)
    assert len(read_wind(tmp_path)) == 3  # a run folder: its wind.csv


@pytest.mark.parametrize(
    "text,needle",
    [
        ("", "empty"),
        ("t,from_deg,speed_mps\n1,2,3\n", "not a wind file"),
        ("t_unix_s,from_deg,speed_mps\n1,2,3\n", "at least 2"),
        ("t_unix_s,from_deg,speed_mps\n1,2,3\n2,x,3\n3,4,5\n", "line 3"),
        ("t_unix_s,from_deg,speed_mps\n1,2,-3\n2,2,3\n", "speed_mps must be >= 0"),
        ("t_unix_s,from_deg,speed_mps\n1,nan,3\n2,2,3\n", "finite"),
    ],
)
def test_refusals_are_one_line(tmp_path, text, needle):
    p = tmp_path / "w.csv"
    p.write_text(text)
    with pytest.raises(GasError, match=needle) as e:
        read_wind(p)
    assert "\n" not in str(e.value)
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(GasError, match="no wind.csv"):
        read_wind(run)


def test_wander_is_smoothed_wrapped_and_the_span_checked():
    t = np.arange(0.0, 600.0, 1.0)
    rng = np.random.default_rng(0)
    slow = 8.0 * np.sin(2 * np.pi * t / 300.0)
    rec = WindRecord(t, (355.0 + slow + rng.normal(0, 3.0, t.size)) % 360.0, np.full(t.size, 4.0))
    wd = rec.wander_deg(t, 355.0, smooth_s=10.0)
    # Across north (355 +- 11 deg wraps): the departure from the mean, not a 360 deg jump.
    assert np.abs(wd).max() < 15.0
    # 10 s of 1 Hz readings average the 3 deg gusts to ~1 deg; the slow swing stays.
    assert np.sqrt(np.mean((wd - slow)[10:-10] ** 2)) < 1.5
    assert np.sqrt(np.mean((rec.wander_deg(t, 355.0, smooth_s=0.0) - slow) ** 2)) > 2.5
    rec.check_spans(np.array([1.0, 599.0]))
    with pytest.raises(GasError, match="does not cover 1 of 2 beams"):
        rec.check_spans(np.array([1.0, 700.0]))


def test_simulated_station_reads_the_plumes_meandering_wind():
    cfg = GasConfig(
        wind=WindConfig(speed_mps=5.0, from_deg=90.0),
        turbulence=TurbulenceConfig(meander_deg=6.0, meander_tau_s=60.0, puff_rel=0.0),
        seed=2,
    )
    plume = Plume(cfg)
    t = np.arange(0.0, 1200.0, 1.0)
    rec = simulated_station(plume, t, np.random.default_rng(0), direction_noise_deg=3.0)
    truth = plume.direction_from_deg(t) - 90.0
    err = rec.wander_deg(t, 90.0, smooth_s=10.0) - truth
    assert np.sqrt(np.mean(err[10:-10] ** 2)) < 2.0 and np.std(truth) > 3.0
    assert rec.mean_speed_mps() == pytest.approx(5.0, rel=0.05)
