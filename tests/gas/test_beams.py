"""Beam integrals (fast adaptive kernel vs scipy quad), exact voxel traversal, sensor model, beams.csv."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lfscan_cli.errors import GasError
from lfscan_cli.gas.beams import BeamSimulator, beam_excess_ppm_m, beam_integral_slow
from lfscan_cli.gas.beamsfile import BEAMS_COLUMNS, Beams, BeamsWriter, read_beams, write_beams
from lfscan_cli.gas.config import GasConfig, SensorConfig, SourceConfig, TurbulenceConfig, WindConfig
from lfscan_cli.gas.plume import Plume
from lfscan_cli.gas.raytrace import line_of_sight_clear, segment_voxels, segment_voxels_slow
from lfscan_cli.world.grid import World


def _plume(**turb) -> Plume:
    return Plume(
        GasConfig(
            sources=(SourceConfig(10.0, 10.0, 1.0, 1.0),),
            wind=WindConfig(from_deg=250.0, stability="E"),
            turbulence=TurbulenceConfig(**turb),
        )
    )


@pytest.mark.parametrize("turb", [{}, {"meander_deg": 8.0, "puff_rel": 0.5}])
def test_adaptive_integral_matches_quad(turb):
    p = _plume(**turb)
    rng = np.random.default_rng(1)
    m = 30
    a = np.c_[rng.uniform(0, 80, m), rng.uniform(0, 80, m), rng.uniform(0, 15, m)]
    b = a + np.c_[rng.normal(0, 15, m), rng.normal(0, 15, m), rng.normal(0, 3, m)]
    b[:, 2] = np.abs(b[:, 2])
    a[:5] = [10.0, 5.0, 1.0]  # beams right past the source, where the plume is sharpest
    b[:5] = [[10.0, 25.0, 1.0], [10.0, 12.0, 1.5], [11.0, 30.0, 0.0], [9.0, 11.0, 3.0], [12.0, 15.0, 1.0]]
    t = rng.uniform(0, 600, m)
    v, err = beam_excess_ppm_m(p, a, b, t)
    ref = np.array([beam_integral_slow(p, a[i], b[i], t[i]) for i in range(m)])
    assert v.max() > 50.0  # the test really crosses the plume
    tol = np.maximum(1e-4, 1e-6 * np.abs(ref))
    assert np.all(np.abs(v - ref) <= tol), np.max(np.abs(v - ref) / tol)
    assert np.all(err <= tol)


def test_segment_voxels_match_slow_walk():
    rng = np.random.default_rng(2)
    shape = (7, 6, 5)
    m = 200
    a = rng.uniform(-3, 30, (m, 3))
    b = rng.uniform(-3, 30, (m, 3))
    a[:20, 2] = 8.0  # exactly on a voxel plane
    b[:20, 2] = 8.0
    b[20:30] = a[20:30] + [4.0, 0.0, 0.0]  # axis-aligned
    flat, length = segment_voxels(a, b, shape, 4.0)
    for i in range(m):
        slow = segment_voxels_slow(a[i], b[i], shape, 4.0)
        fast = [(int(f), float(ln)) for f, ln in zip(flat[i], length[i], strict=True) if ln > 0]
        assert len(fast) == len(slow)
        for (f, ln), (v, ls) in zip(fast, slow, strict=True):
            assert ln == pytest.approx(ls, abs=1e-9)
            assert f == (-1 if v is None else np.ravel_multi_index(v, shape))
        assert length[i].sum() == pytest.approx(np.linalg.norm(b[i] - a[i]))


def test_line_of_sight_uses_the_occupancy():
    occ = np.zeros((5, 5, 3), dtype=bool)
    occ[2, 2, 1] = True
    w = World(occ, 2.0)
    a = np.array([[1.0, 5.0, 3.0], [1.0, 5.0, 5.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    b = np.array([[9.0, 5.0, 3.0], [9.0, 5.0, 5.0], [1.0, 1.0, 7.0], [1.0, 1.0, 5.9]])
    # through the block / above it / leaving the grid top / just inside
    assert line_of_sight_clear(w.occupied, w.voxel_m, a, b).tolist() == [False, True, False, True]


def test_sensor_noise_floor_and_blocked_beams():
    p = _plume()
    occ = np.zeros((20, 20, 8), dtype=bool)
    occ[:, :, 0] = True
    occ[5, 5, :4] = True
    w = World(occ, 4.0)
    sens = SensorConfig(noise_ppm_m=2.0, noise_rel=0.05, floor_ppm_m=5.0, max_range_m=50.0)
    sim = BeamSimulator(p, w, sens, seed=0)
    m = 4000
    a = np.tile([30.0, 40.0, 10.0], (m, 1))
    b = np.tile([30.0, 52.0, 10.0], (m, 1))
    true = sim.true_ppm_m(None, a[:1], b[:1])[0]
    got, ok = sim.measure(None, a, b)
    assert ok.all()
    sd = np.sqrt(2.0**2 + (0.05 * true) ** 2)
    assert got.mean() == pytest.approx(true, abs=4 * sd / np.sqrt(m))
    assert got.std() == pytest.approx(sd, rel=0.06)
    # Blocked (through the tower at voxel (5, 5)), too long, and below the floor.
    v, ok = sim.measure(None, [[22.0, 10.0, 6.0], [4.0, 4.0, 20.0]], [[22.0, 30.0, 6.0], [70.0, 70.0, 20.0]])
    assert not ok.any() and np.isnan(v).all()
    short = BeamSimulator(p, w, dataclasses.replace(sens, noise_ppm_m=0.0, noise_rel=0.0), seed=0)
    v, ok = short.measure(None, [[60.0, 60.0, 20.0]], [[60.0, 61.0, 20.0]])  # 1.9 ppm*m < 5
    assert ok[0] and v[0] == 0.0


def test_beams_file_round_trip_and_refusals(tmp_path):
    rng = np.random.default_rng(0)
    m = 50
    beams = Beams(
        1.7e9 + np.arange(m) * 0.1,
        np.c_[47.39 + rng.uniform(0, 1e-3, m), 8.54 + rng.uniform(0, 1e-3, m), 500 + rng.uniform(0, 30, m)],
        np.c_[47.39 + rng.uniform(0, 1e-3, m), 8.54 + rng.uniform(0, 1e-3, m), 500 + rng.uniform(0, 30, m)],
        rng.uniform(10, 90, m),
    )
    p = write_beams(tmp_path / "beams.csv", beams)
    assert p.read_text().splitlines()[0] == ",".join(BEAMS_COLUMNS)
    back = read_beams(tmp_path)  # a run folder works too
    np.testing.assert_allclose(back.t_unix_s, beams.t_unix_s, atol=1e-3)
    np.testing.assert_allclose(back.leader_lla[:, :2], beams.leader_lla[:, :2], atol=1e-8)
    np.testing.assert_allclose(back.follower_lla[:, 2], beams.follower_lla[:, 2], atol=1e-3)
    np.testing.assert_allclose(back.ppm_m, beams.ppm_m, atol=1e-4)
    # Appending writer + a torn last line (a flight cut off mid-write) keeps every whole row.
    q = tmp_path / "b2.csv"
    with BeamsWriter(q) as wr:
        wr.write(beams.t_unix_s[:3], beams.leader_lla[:3], beams.follower_lla[:3], beams.ppm_m[:3])
    with BeamsWriter(q) as wr:
        wr.write(beams.t_unix_s[3], beams.leader_lla[3], beams.follower_lla[3], beams.ppm_m[3])
    q.write_text(q.read_text() + "1700000000.5,47.39,8.5")
    assert len(read_beams(q)) == 4
    bad = tmp_path / "bad.csv"
    for text, msg in [
        ("", "empty"),
        ("a,b\n1,2\n", "header"),
        (",".join(BEAMS_COLUMNS) + "\n", "no beams"),
        (",".join(BEAMS_COLUMNS) + "\n1,2,3\n4,5,6,7,8,9,10,11\n", "line 2"),
        (",".join(BEAMS_COLUMNS) + "\n1,95,3,4,5,6,7,8\n", "latitude"),
        (",".join(BEAMS_COLUMNS) + "\n1,45,3,4,5,6,7,nan\n", "finite"),
    ]:
        bad.write_text(text)
        with pytest.raises(GasError, match=msg):
            read_beams(bad)
    bad.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(GasError, match="not"):
        read_beams(bad)
    with pytest.raises(GasError, match="no beams.csv"):
        read_beams(tmp_path / "empty_run_folder_that_exists" if (tmp_path / "x").mkdir() else tmp_path / "x")
