"""The in-flight recorder: beams at the sensor's rate from live telemetry, appended to beams.csv."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from lfscan_cli.gas.beams import BeamSimulator
from lfscan_cli.gas.beamsfile import read_beams
from lfscan_cli.gas.config import GasConfig, SensorConfig, SourceConfig, WindConfig
from lfscan_cli.gas.plume import Plume
from lfscan_cli.gas.recorder import GasRecorder
from lfscan_cli.world.grid import World


def test_recorder_writes_exact_beams_at_the_rate(tmp_path):
    occ = np.zeros((16, 16, 8), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0, (47.0, 8.0, 400.0))
    cfg = GasConfig(
        sources=(SourceConfig(20.0, 10.0, 1.0, 2.0),),
        wind=WindConfig(from_deg=270.0),
        sensor=SensorConfig(rate_hz=20.0, noise_ppm_m=0.0, noise_rel=0.0, floor_ppm_m=0.0),
    )
    t0 = time.time()

    def state(east_m: float, age_s: float = 0.0):
        lat, lon, alt = w.voxel_to_lla(np.array([5.0, 0.0, 1.5]))  # north 22 m, 10 m up
        n, e, d = w.lla_to_ned(lat, lon, alt)
        import pymap3d

        la, lo, al = pymap3d.ned2geodetic(float(n), east_m, float(d), *w.origin_lla)
        return SimpleNamespace(
            lat_deg=float(la), lon_deg=float(lo), alt_m=float(al), vn_m_s=0.0, ve_m_s=0.0, vd_m_s=0.0,
            t_position_unix_s=time.time() - age_s,
        )  # fmt: skip

    stale = {"on": False}

    def states():
        return state(30.0), state(42.0, 5.0 if stale["on"] else 0.0)

    rec = GasRecorder(cfg, w, tmp_path)
    rec.start(states)

    def wait_for(pred, timeout_s: float = 20.0) -> None:  # a busy machine may starve the thread
        t_end = time.monotonic() + timeout_s
        while not pred() and time.monotonic() < t_end:
            time.sleep(0.02)

    wait_for(lambda: rec.beams >= 6)
    stale["on"] = True
    wait_for(lambda: rec.stale >= 1)
    s = rec.stop()
    beams = read_beams(tmp_path / "beams.csv")
    assert s["beams"] == len(beams) >= 5 and s["stale_positions"] >= 1
    assert np.all(np.diff(beams.t_unix_s) > 0.03) and beams.t_unix_s[0] >= t0
    # The value of each row is the exact integral between its two positions at its time.
    a, b = beams.local_m(w)
    ref = BeamSimulator(Plume(cfg, w), w).true_ppm_m(beams.t_unix_s, a, b)
    np.testing.assert_allclose(beams.ppm_m, ref, atol=0.02)  # the file keeps positions to ~1 mm
    assert ref.min() > 12 * 1.9 + 1.0  # the beam crosses the plume 20-32 m downwind of the source
    np.testing.assert_allclose(np.linalg.norm(b - a, axis=1), 12.0, atol=0.01)
    assert s["error"] is None
    # The site's station: a reading a second from the start, the plume's wind (from 270 deg, 3 deg gusts).
    lines = (tmp_path / "wind.csv").read_text().splitlines()
    assert lines[0] == "t_unix_s,from_deg,speed_mps" and s["wind_readings"] == len(lines) - 1 >= 1
    t_w, d_w, v_w = (float(x) for x in lines[1].split(","))
    assert t_w >= t0 and abs(d_w - 270.0) < 15.0 and v_w > 0


def test_noise_streams_differ_and_stream_0_is_the_single_run():
    """A campaign's sorties draw their own sensor noise (the same seed used to repeat sortie 1's draws)."""
    occ = np.zeros((16, 16, 8), dtype=bool)
    w = World(occ, 4.0, (47.0, 8.0, 400.0))
    cfg = GasConfig(sources=(SourceConfig(20.0, 10.0, 1.0, 2.0),), wind=WindConfig(from_deg=270.0))
    a = np.tile([[22.0, 30.0, 10.0]], (50, 1))
    b = np.tile([[22.0, 42.0, 10.0]], (50, 1))
    t = np.arange(50.0)

    def noise(**kw):
        sim = BeamSimulator(Plume(cfg, w), w, **kw)
        y, ok = sim.measure(t, a, b)
        assert ok.all()
        return y - sim.true_ppm_m(t, a, b)

    n0, n0_again, n1, n2 = noise(), noise(noise_stream=0), noise(noise_stream=1), noise(noise_stream=2)
    np.testing.assert_array_equal(n0, n0_again)  # seeded: the single run is reproducible, as before
    assert np.std(n0) > 0.5  # the default sensor's 1 ppm*m noise is there
    assert abs(np.corrcoef(n0, n1)[0, 1]) < 0.5 and abs(np.corrcoef(n1, n2)[0, 1]) < 0.5
