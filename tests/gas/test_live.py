"""Live gas features (gas/live.py): the env's definitions, from a beams.csv as it is written.

Cheap (about a second): beams written row by row with the flight's BeamsWriter into a file that the
live reader tails; the features against the formulas written out here; a campaign's carried rows
feed the map but never "last"; the env still writes its gas features through the same function; the
step's beam is the env's one beam per step; the sensor's noise stays out of the features.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfscan_cli.env.config import EnvConfig
from lfscan_cli.errors import GasError
from lfscan_cli.gas.beamsfile import BeamsWriter
from lfscan_cli.gas.config import WindConfig
from lfscan_cli.gas.live import LiveGasFeatures, excess_feature, replay_features
from lfscan_cli.world import WorldConfig, generate_world


@pytest.fixture(scope="module")
def world():
    return generate_world(WorldConfig(size_n_vox=16, size_e_vox=16, size_u_vox=8, voxel_m=4.0), 0)


def _lla(world, n, e, up):
    import pymap3d

    return pymap3d.ned2geodetic(n, e, -up, *world.origin_lla)


def _beam(world, leader_ne, ppm_m, t, length_m=12.0):
    """One row: leader at (north, east) 20 m up, follower `length_m` east of it."""
    n, e = leader_ne
    return [t], [_lla(world, n, e, 20.0)], [_lla(world, n, e + length_m, 20.0)], [ppm_m]


def test_features_follow_the_rows_written_since_the_previous_decision(world, tmp_path) -> None:
    cfg = EnvConfig()  # coarse blocks off: 4 x 4
    wind = WindConfig(speed_mps=12.0, from_deg=270.0)
    path = tmp_path / "beams.csv"
    live = LiveGasFeatures(path, world, cfg, wind)
    f, rec = live.decide()  # no file yet: only the wind
    np.testing.assert_allclose(
        f[:3], [-math.cos(math.radians(270)), -math.sin(math.radians(270)), 1.0], atol=1e-7
    )
    assert rec == {
        "beams_read": 0, "new_beams": 0, "step_beams": 0, "features": [float(x) for x in f], "take_off_beams": 0
    }  # fmt: skip
    assert f[3:].max() == 0
    bg = 1.9 * 12.0
    w = BeamsWriter(path)
    w.write(*_beam(world, (5.0, 5.0), bg + 40.0, 1.0))  # block 0: excess 40
    w.write(*_beam(world, (40.0, 20.0), bg + 3.0, 2.0))  # north block 2, east block 1 -> 9: excess 3
    f, rec = live.decide()
    assert rec["beams_read"] == 2 and rec["new_beams"] == 2
    assert f[3] == pytest.approx(excess_feature(3.0), abs=1e-4)  # the newest beam
    assert f[4] == pytest.approx(excess_feature(40.0), abs=1e-4)  # the largest so far
    blocks = np.zeros(16)
    blocks[0], blocks[2 * 4 + 1] = 40.0, 3.0
    np.testing.assert_allclose(f[5:], excess_feature(blocks), atol=1e-4)
    # A row half written when the policy decides is read at the next decision.
    w.close()
    with path.open("a") as fh:
        fh.write("3.000,47.3")
        fh.flush()
        f, rec = live.decide()
        assert rec["new_beams"] == 0 and f[3] == 0.0 and f[4] == pytest.approx(excess_feature(40.0), abs=1e-4)
    path.write_text(path.read_text()[: -len("3.000,47.3")])
    w = BeamsWriter(path)
    w.write(*_beam(world, (5.0, 5.0), bg - 2.0, 3.0))  # below background: feature 0, the maxima stay
    w.close()
    f, rec = live.decide()
    assert rec == {"beams_read": 3, "new_beams": 1, "step_beams": 1, "features": [float(x) for x in f]}
    assert f[3] == 0.0 and f[5] == pytest.approx(excess_feature(40.0), abs=1e-4)


def test_carried_beams_feed_the_map_not_the_last_beam(world, tmp_path) -> None:
    from lfscan_cli.gas.beamsfile import read_beams

    cfg = EnvConfig(coarse_blocks=(2, 2, 2))
    wind = WindConfig(speed_mps=4.0, from_deg=180.0)
    path = tmp_path / "beams.csv"
    with BeamsWriter(path) as w:
        w.write(*_beam(world, (50.0, 50.0), 1.9 * 12 + 80.0, 1.0))  # an earlier sortie's: block 3
    live = LiveGasFeatures(path, world, cfg, wind, carried=1)
    f, rec = live.decide()
    assert f.shape == (9,) and rec["beams_read"] == 1 and rec["new_beams"] == 0
    assert f[3] == 0.0 and f[4] == pytest.approx(excess_feature(80.0), abs=1e-4)
    assert f[8] == pytest.approx(excess_feature(80.0), abs=1e-4) and f[5:8].max() == 0.0
    with BeamsWriter(path) as w:
        w.write(*_beam(world, (5.0, 5.0), 1.9 * 12 + 10.0, 2.0))
    f2, rec2 = live.decide()
    assert rec2["new_beams"] == 1 and f2[3] == pytest.approx(excess_feature(10.0), abs=1e-4)
    # The replay from the finished file gives what the flight saw, decision by decision.
    np.testing.assert_array_equal(
        replay_features(read_beams(path), world, cfg, wind, [1, 2], carried=1), np.stack([f, f2])
    )


def test_a_file_that_is_not_a_beams_file_is_one_error(world, tmp_path) -> None:
    path = tmp_path / "beams.csv"
    path.write_text("time,value\n1,2\n")
    with pytest.raises(GasError, match="not a beams file"):
        LiveGasFeatures(path, world, EnvConfig(), WindConfig()).decide()


def test_env_gas_features_use_the_shared_function(monkeypatch) -> None:
    """The batched env writes its gas features through gas.live.write_gas_features (one definition)."""
    import lfscan_cli.gas.live as live
    from lfscan_cli.env.batched import BatchedScanEnv
    from lfscan_cli.gas.config import gas_config_from_dict

    calls = []
    real = live.write_gas_features

    def spy(out, *args):
        calls.append(out.shape)
        real(out, *args)

    monkeypatch.setattr(live, "write_gas_features", spy)
    gas = gas_config_from_dict({"observe": True, "episode": {"randomize": True}})
    env = BatchedScanEnv(EnvConfig(max_steps=10, world_pool_size=2, gas=gas), num_envs=3, seed=0)
    env.reset()
    obs, *_ = env.step(np.zeros(3, dtype=np.int64))
    assert calls and all(c[1] == 21 for c in calls)
    want = np.zeros((3, 21), dtype=np.float32)
    real(want, env._gas_wind[:, :2], env._gas_wind[:, 2], env._gas_last, env._gas_max, env._gas_block_max)
    np.testing.assert_array_equal(obs["vec"][:, -21:], want)


def test_frame_features_in_flight_are_the_envs(world, tmp_path) -> None:
    """`[gas] observe_frame`: 3 more features from the leader's voxel at the decision, as the env has them."""
    from lfscan_cli.gas.config import gas_config_from_dict
    from lfscan_cli.gas.live import frame_features, gas_feature_count

    cfg = EnvConfig(gas=gas_config_from_dict({"observe": True, "observe_frame": True}))
    wind = WindConfig(speed_mps=4.0, from_deg=200.0)
    live = LiveGasFeatures(tmp_path / "beams.csv", world, cfg, wind)
    assert gas_feature_count(cfg) == live.count == 5 + cfg.coarse_blocks[0] * cfg.coarse_blocks[1] + 3
    lv = np.array([3, 11, 6])
    f, rec = live.decide(lv)
    g = world.ground_top_vox()[3, 11]
    want = frame_features(live.downwind_ne[None], lv[None], np.array([g]), world.shape)[0]
    np.testing.assert_allclose(f[-3:], want, atol=1e-7)
    # By hand: downwind from 200 deg is (cos 20, sin 20) north-east; the leader's centre is (-4.5, 3.5)
    # voxels from the grid's centre; half the shorter edge is 8 voxels.
    dn, de = np.cos(np.radians(20.0)), np.sin(np.radians(20.0))
    assert f[-3] == pytest.approx((-4.5 * dn + 3.5 * de) / 8.0, abs=1e-6)
    assert f[-2] == pytest.approx((-4.5 * -de + 3.5 * dn) / 8.0, abs=1e-6)
    assert f[-1] == pytest.approx(max(6 - g, 0) / 8.0, abs=1e-6) and rec["leader_vox"] == [3, 11, 6]
    with pytest.raises(ValueError, match="leader's voxel"):
        live.decide()


def test_a_damaged_row_is_one_error(world, tmp_path) -> None:
    path = tmp_path / "beams.csv"
    with BeamsWriter(path) as w:
        w.write(*_beam(world, (5.0, 5.0), 30.0, 1.0))
    with path.open("a") as fh:
        fh.write("2.0,47.1,8.5,500\n")  # 4 of 8 columns
    with pytest.raises(GasError, match="not 8 numbers"):
        LiveGasFeatures(path, world, EnvConfig(), WindConfig()).decide()


def _vox_beam(world, lv, fv, excess, t, bg=1.9):
    """A row between the centres of voxels `lv` and `fv` reading background + `excess`."""
    import pymap3d

    v = world.voxel_m
    a, b = (np.asarray(lv) + 0.5) * v, (np.asarray(fv) + 0.5) * v
    la = pymap3d.ned2geodetic(a[0], a[1], -a[2], *world.origin_lla)
    fo = pymap3d.ned2geodetic(b[0], b[1], -b[2], *world.origin_lla)
    return [t], [la], [fo], [bg * float(np.linalg.norm(b - a)) + excess]


def test_the_steps_beam_is_the_envs_one_beam_per_step(world, tmp_path) -> None:
    """The env measures one beam per step, between the pair's voxels after it: in flight "last" is the
    mean of the step's beams in the decision's voxels (their value when constant), not the newest."""
    cfg = EnvConfig()
    path = tmp_path / "beams.csv"
    live = LiveGasFeatures(path, world, cfg, WindConfig())
    lv, fv = np.array([2, 2, 5]), np.array([2, 5, 5])
    live.decide(lv, fv)  # the mission's first decision
    with BeamsWriter(path) as w:
        w.write(*_vox_beam(world, lv - [1, 0, 0], fv - [1, 0, 0], 30.0, 1.0))  # on the way: elsewhere
        for k, x in enumerate((8.0, 12.0, 10.0)):  # hovering where it arrived
            w.write(*_vox_beam(world, lv, fv, x, 2.0 + k))
        w.write(*_vox_beam(world, lv + [0, 0, 1], fv + [0, 0, 1], 50.0, 6.0))  # newest, another voxel
    f, rec = live.decide(lv, fv)
    assert rec["step_beams"] == 3 and rec["follower_vox"] == [2, 5, 5]
    assert f[3] == pytest.approx(excess_feature(10.0), abs=1e-4)
    assert f[4] == pytest.approx(excess_feature(50.0), abs=1e-4)  # the map still takes every beam
    # No beam in the decision's voxels (or no voxels given): the newest beam of the step.
    with BeamsWriter(path) as w:
        w.write(*_vox_beam(world, lv, fv, 7.0, 7.0))
        w.write(*_vox_beam(world, lv + [1, 0, 0], fv + [1, 0, 0], 4.0, 8.0))
    f, rec = live.decide(lv + [5, 5, 0], fv + [5, 5, 0])
    assert rec["step_beams"] == 1 and f[3] == pytest.approx(excess_feature(4.0), abs=1e-4)
    f, rec = live.decide(lv, fv)  # nothing new: the env's blocked beam
    assert rec["step_beams"] == 0 and f[3] == 0.0


def test_the_sensors_noise_stays_out_of_the_features(world, tmp_path) -> None:
    """Noise-only beams (the simulated laser's noise model, seeded) lift the block map to about 0.08
    without the gate and leave it at 0 with it; a plume's excess passes unchanged; the mean of the
    step's beams shows an excess no single noisy beam could."""
    from lfscan_cli.gas.beamsfile import Beams
    from lfscan_cli.gas.config import SensorConfig
    from lfscan_cli.gas.live import noise_gate, noise_sd_ppm_m

    sensor = SensorConfig()
    assert noise_gate(3.0, 25.0, None) == 3.0  # noise-free (the env's beams): unchanged
    sd = noise_sd_ppm_m(25.8, sensor)
    assert sd == pytest.approx(math.hypot(1.0, 0.02 * 25.8))
    assert noise_gate(3.0, 25.8, sensor) == 0.0 and noise_gate(40.0, 62.8, sensor) == 40.0
    assert noise_gate(3.0, 25.8, sensor, n=9) == 3.0  # 4 sd / 3 = 1.5
    rng = np.random.default_rng(7)
    m = 3000
    t = np.arange(m, dtype=np.float64)
    n_m = rng.uniform(2.0, 60.0, m)
    e_m = rng.uniform(2.0, 60.0, m)
    lla = np.stack(_lla(world, n_m, e_m, np.full(m, 20.0)), axis=1)
    fla = np.stack(_lla(world, n_m, e_m + 12.0, np.full(m, 20.0)), axis=1)
    true = np.full(m, 1.9 * 12.0)
    noisy = true + noise_sd_ppm_m(true, sensor) * rng.standard_normal(m)
    beams = Beams(t, lla, fla, noisy)
    cfg, wind = EnvConfig(), WindConfig()
    plain = replay_features(beams, world, cfg, wind, [0, m])[1]
    gated = replay_features(beams, world, cfg, wind, [0, m], sensor=sensor)[1]
    assert plain[5:].min() > 0.05 and 0.07 < plain[5:].mean() < 0.09 and plain[4] > 0.09  # noise alone
    assert gated[3:].max() == 0.0
    # A crossing: 9 beams reading 3 ppm*m above the background at the decision's voxels.
    path = tmp_path / "beams.csv"
    live = LiveGasFeatures(path, world, cfg, wind, sensor=sensor)
    lv, fv = np.array([3, 3, 5]), np.array([3, 6, 5])
    live.decide(lv, fv)
    with BeamsWriter(path) as w:
        for k in range(9):
            w.write(*_vox_beam(world, lv, fv, 3.0 + (0.5 if k % 2 else -0.5) * (k < 8), float(k)))
    f, rec = live.decide(lv, fv)
    assert rec["step_beams"] == 9 and f[3] == pytest.approx(excess_feature(3.0), abs=1e-4)
    assert f[4] == f[3] and f[5:].max() == f[3]  # the step's beam is in the map, no single beam is


def test_beams_that_stopped_coming_are_one_error(world, tmp_path) -> None:
    """The flight's recorder failed: the decision raises (the flight returns both) instead of going blind."""
    live = LiveGasFeatures(tmp_path / "beams.csv", world, EnvConfig(), WindConfig())
    why = [None]
    live.feed_error = lambda: why[0]
    live.decide()
    why[0] = "OSError: disk full"
    with pytest.raises(GasError, match=r"beams stopped \(OSError: disk full\)"):
        live.decide()


def test_the_take_offs_beams_are_not_in_the_features(world, tmp_path) -> None:
    """The env's episode starts at the launch voxels with nothing measured: the beams before the first
    decision (take-off, climb to formation) stay in beams.csv, out of the features; carried ones count."""
    path = tmp_path / "beams.csv"
    with BeamsWriter(path) as w:
        w.write(*_beam(world, (50.0, 50.0), 1.9 * 12 + 80.0, 1.0))  # an earlier sortie's
        w.write(*_beam(world, (5.0, 5.0), 1.9 * 12 + 300.0, 2.0))  # climbing through a plume at launch
    live = LiveGasFeatures(path, world, EnvConfig(), WindConfig(), carried=1)
    f, rec = live.decide()
    assert rec["take_off_beams"] == 1 and rec["beams_read"] == 2 and rec["step_beams"] == 0
    assert f[3] == 0.0 and f[4] == pytest.approx(excess_feature(80.0), abs=1e-4) and f[5] == 0.0
    with BeamsWriter(path) as w:
        w.write(*_beam(world, (5.0, 5.0), 1.9 * 12 + 30.0, 3.0))
    f, rec = live.decide()
    assert "take_off_beams" not in rec and f[3] == pytest.approx(excess_feature(30.0), abs=1e-4)
    assert f[5] == f[3]
