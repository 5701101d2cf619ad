"""The plume against hand-computed textbook values, and conservation of mass through downwind planes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfscan_cli.config import from_dict
from lfscan_cli.errors import ConfigError
from lfscan_cli.gas.config import GasConfig, SourceConfig, WindConfig, load_gas_config
from lfscan_cli.gas.plume import Plume, briggs_sigmas, voxel_mean_excess_ppm, wind_to_unit


def _plume(h=0.0, q=1.0, stability="D", terrain="rural", speed=5.0, from_deg=180.0, **kw) -> Plume:
    cfg = GasConfig(
        sources=(SourceConfig(north_m=0.0, east_m=0.0, height_m=h, rate_g_s=q),),
        wind=WindConfig(speed_mps=speed, from_deg=from_deg, stability=stability, terrain=terrain),
        source_sigma_m=0.01,
        **kw,
    )
    return Plume(cfg)


def test_briggs_sigmas_by_hand():
    # Briggs rural D at 500 m: sy = 0.08 x / sqrt(1 + 0.0001 x), sz = 0.06 x / sqrt(1 + 0.0015 x).
    sy, sz = briggs_sigmas(500.0, "D", "rural")
    assert sy == pytest.approx(39.0360, rel=1e-5)
    assert sz == pytest.approx(22.6779, rel=1e-5)
    # Rural F at 1 km: sz = 0.016 x / (1 + 0.0003 x) = 12.3077 m; urban C: sz = 0.20 x.
    assert briggs_sigmas(1000.0, "F")[1] == pytest.approx(12.3077, rel=1e-5)
    assert briggs_sigmas(300.0, "C", "urban")[1] == pytest.approx(60.0)
    # More unstable spreads more at the same distance.
    s = [briggs_sigmas(200.0, c)[1] for c in "ABCDEF"]
    assert all(a > b for a, b in zip(s, s[1:], strict=False))


def test_ground_level_centreline_by_hand():
    # Ground release, ground receptor: C = Q / (pi u sy sz) (reflection doubles the half-space term).
    # Q = 1 g/s, u = 5 m/s: 1 / (pi * 5 * 39.0360 * 22.6779) = 7.1914e-5 g/m3 at x = 500 m (class D).
    p = _plume(h=0.0)
    assert p.excess_g_m3(500.0, 0.0, 0.0) == pytest.approx(7.1914e-5, rel=2e-4)
    # In ppm at 288.15 K and 101325 Pa (1 g/m3 = 1473.84 ppm of methane): 0.10599 ppm.
    assert p.config.ppm_per_g_m3 == pytest.approx(1473.84, rel=1e-5)
    assert p.excess_ppm(500.0, 0.0, 0.0) == pytest.approx(0.10599, rel=3e-4)


def test_elevated_stable_source_by_hand():
    # Class F, H = 20 m, wind from the west (blows east); u at 20 m = 5 * 2^0.55 = 7.3204 m/s.
    # C(1 km, 0, 0) = Q / (pi u sy sz) exp(-H^2 / 2 sz^2) = 2.4738e-5 g/m3 (sy 38.1385, sz 12.3077).
    p = _plume(h=20.0, stability="F", from_deg=270.0)
    assert p.transport_speed_mps[0] == pytest.approx(7.3204, rel=1e-4)
    assert p.excess_g_m3(0.0, 1000.0, 0.0) == pytest.approx(2.4738e-5, rel=2e-4)
    # Upwind, crosswind far out and underground: nothing.
    assert p.excess_g_m3(0.0, -100.0, 20.0) == 0.0
    assert p.excess_g_m3(0.0, 100.0, -1.0) == 0.0
    assert p.excess_g_m3(1000.0, 100.0, 20.0) < 1e-30


def test_wind_direction_is_meteorological():
    n, e = wind_to_unit(270.0)  # from the west -> towards the east
    assert (n, e) == pytest.approx((0.0, 1.0), abs=1e-12)
    n, e = wind_to_unit(0.0)  # from the north -> towards the south
    assert (n, e) == pytest.approx((-1.0, 0.0), abs=1e-12)
    p = _plume(from_deg=45.0)  # from the north-east: the plume lies to the south-west
    assert p.excess_g_m3(-50.0, -50.0, 1.0) > 0.0
    assert p.excess_g_m3(50.0, 50.0, 1.0) == 0.0


@pytest.mark.parametrize(
    "stability,terrain,h,x",
    [
        ("C", "rural", 0.0, 30.0),
        ("D", "rural", 2.0, 120.0),
        ("E", "rural", 5.0, 400.0),
        ("F", "urban", 10.0, 60.0),
        ("A", "urban", 1.0, 250.0),
    ],
)
def test_crosswind_integrated_flux_equals_the_rate(stability, terrain, h, x):
    # u * integral over y and z >= 0 of C = Q at every downwind distance (ground reflection).
    q = 2.5
    p = _plume(h=h, q=q, stability=stability, terrain=terrain, from_deg=270.0)
    sy, sz = briggs_sigmas(x, stability, terrain)
    y = np.linspace(-8 * sy, 8 * sy, 801)
    z = np.linspace(0.0, h + 8 * sz, 801)
    yy, zz = np.meshgrid(y, z, indexing="ij")
    c = p.excess_g_m3(-yy, np.full_like(yy, x), zz)  # crosswind of a west wind is north-south
    integral = np.trapezoid(np.trapezoid(c, z, axis=1), y)
    assert p.transport_speed_mps[0] * integral == pytest.approx(q, rel=2e-3)


def test_two_sources_add_and_voxel_mean_conserves():
    cfg = GasConfig(
        sources=(SourceConfig(10.0, 10.0, 1.0, 1.0), SourceConfig(30.0, 5.0, 2.0, 0.5)),
        wind=WindConfig(from_deg=200.0),
    )
    both = Plume(cfg)
    a = Plume(GasConfig(sources=cfg.sources[:1], wind=cfg.wind))
    b = Plume(GasConfig(sources=cfg.sources[1:], wind=cfg.wind))
    pts = np.random.default_rng(0).uniform([0, 0, 0], [80, 60, 20], (200, 3))
    np.testing.assert_allclose(
        both.excess_g_m3(*pts.T), a.excess_g_m3(*pts.T) + b.excess_g_m3(*pts.T), rtol=1e-12
    )


def test_voxel_mean_field_against_pointwise_average():
    from lfscan_cli.world.grid import World

    occ = np.zeros((6, 6, 4), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0)
    cfg = GasConfig(sources=(SourceConfig(2.0, 2.0, 0.5, 1.0),), wind=WindConfig(from_deg=225.0))
    p = Plume(cfg, w)
    f = voxel_mean_excess_ppm(p, w, points=8)
    assert f[:, :, 0].max() == 0.0  # occupied voxels are 0
    # One voxel by brute force: mean over a fine grid of its points.
    g = (np.arange(40) + 0.5) / 40 * 4.0
    nn, ee, uu = np.meshgrid(12 + g, 12 + g, 8 + g, indexing="ij")
    brute = p.excess_ppm(nn, ee, uu).mean()
    assert f[3, 3, 2] == pytest.approx(brute, rel=5e-3)
    # The default 4-point rule is within a few percent one voxel from the source.
    assert voxel_mean_excess_ppm(p, w)[3, 3, 2] == pytest.approx(brute, rel=0.05)


def test_meandering_and_puffs_are_seeded_and_keep_the_mean():
    p1 = _plume(h=1.0, from_deg=270.0, seed=3)
    cfg = p1.config
    import dataclasses

    turb = dataclasses.replace(cfg.turbulence, meander_deg=10.0, meander_tau_s=30.0, puff_rel=0.5)
    a = Plume(dataclasses.replace(cfg, turbulence=turb))
    b = Plume(dataclasses.replace(cfg, turbulence=turb))
    c = Plume(dataclasses.replace(cfg, turbulence=turb, seed=4))
    t = np.linspace(0, 3000, 4001)
    da = a.direction_from_deg(t)
    np.testing.assert_array_equal(da, b.direction_from_deg(t))
    assert not np.array_equal(da, c.direction_from_deg(t))
    assert np.std(da) == pytest.approx(10.0, rel=0.35)
    assert abs(np.mean(da) - 270.0) < 5.0
    # Steady when no time is given; unsteady in time; the puff factor has mean ~1 along the plume.
    assert a.excess_g_m3(0.0, 50.0, 1.0) == p1.excess_g_m3(0.0, 50.0, 1.0)
    ts = np.linspace(0, 5000, 20001)
    plain = Plume(dataclasses.replace(cfg, turbulence=dataclasses.replace(turb, meander_deg=0.0)))
    ratio = plain.excess_g_m3(0.0, 50.0, 1.0, ts) / plume_steady(plain)
    assert ratio.std() == pytest.approx(0.5, rel=0.3)
    assert ratio.mean() == pytest.approx(1.0, abs=0.12)


def plume_steady(p: Plume) -> float:
    return float(p.excess_g_m3(0.0, 50.0, 1.0))


def test_config_table_and_refusals(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text(
        "[gas]\nbackground_ppm = 2.0\n[gas.wind]\nspeed_mps = 3\nfrom_deg = 90\nstability = 'E'\n"
        "[[gas.sources]]\nnorth_m = 5\neast_m = 6\nheight_m = 1\nrate_g_s = 0.3\n"
    )
    g = load_gas_config(f)
    assert g.sources[0].rate_g_s == 0.3 and g.wind.stability == "E" and g.background_ppm == 2.0
    assert g.wind.exponent == 0.35  # class E rural default
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(GasConfig, {"wind": {"speed": 3}}, where="gas")
    with pytest.raises(ConfigError, match="speed_mps"):
        from_dict(GasConfig, {"wind": {"speed_mps": 0.0}}, where="gas")
    with pytest.raises(ConfigError, match="finite"):
        from_dict(GasConfig, {"background_ppm": math.nan}, where="gas")
    with pytest.raises(ConfigError, match="stability"):
        from_dict(GasConfig, {"wind": {"stability": "G"}}, where="gas")
    with pytest.raises(ConfigError, match=r"gas.temperature_k must be a finite number in \[150, 350\]"):
        from_dict(GasConfig, {"temperature_k": 15.0}, where="gas")
    (tmp_path / "n.toml").write_text("[env]\n")
    with pytest.raises(ConfigError, match=r"no \[gas\]"):
        load_gas_config(tmp_path / "n.toml")


def test_example_plume_toml_loads():
    from pathlib import Path

    g = load_gas_config(Path(__file__).parents[2] / "examples" / "plume.toml")
    assert g.sources and g.sensor.rate_hz > 0


def test_the_stack_example_is_the_example_plume_raised_above_sitls_floor():
    """examples/plume_stack.toml is plume.toml with the release 8 m up: near the source (8-32 m
    downwind) the ground release's time-mean plume peaks below 16 m in examples/world.npz's frame,
    under ArduPilot SITL's flat-ground floor (targets >= 17 m there), the stack's at 16 m or above."""
    import dataclasses
    from pathlib import Path

    from lfscan_cli.gas.plume import voxel_mean_excess_ppm
    from lfscan_cli.world.grid import load_world

    ex = Path(__file__).parents[2] / "examples"
    ground, stack = (load_gas_config(ex / f) for f in ("plume.toml", "plume_stack.toml"))
    assert stack.sources[0].height_m == 8.0
    assert dataclasses.replace(stack, sources=ground.sources) == ground
    world = load_world(ex / "world.npz")
    for g, low in ((ground, True), (stack, False)):
        field = voxel_mean_excess_ppm(Plume(g, world), world, points=2)
        near = field[15:17, 7:13, :]  # north 60-68 m, east 28-52 m (the source: north 64, east 20)
        z_peak_m = (np.unravel_index(int(np.argmax(near)), near.shape)[2] + 0.5) * world.voxel_m
        assert (z_peak_m < 16.0) == low, (z_peak_m, low)


def test_every_number_of_the_gas_config_has_a_range():
    from lfscan_cli.config import unranged_numbers
    from lfscan_cli.gas.config import SensorConfig, TurbulenceConfig

    for cls in (GasConfig, SourceConfig, WindConfig, TurbulenceConfig, SensorConfig):
        assert unranged_numbers(cls) == []
