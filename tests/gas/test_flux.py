"""Emission rate: source inversion and mass balance on simulated beams with a known source."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.errors import GasError
from lfscan_cli.gas.beams import BeamSimulator
from lfscan_cli.gas.config import GasConfig, SourceConfig, WindConfig
from lfscan_cli.gas.flux import FluxConfig, check_wind, invert_source, mass_balance, slab_fluxes
from lfscan_cli.gas.plume import Plume
from lfscan_cli.gas.reconstruct import build_system_local, reconstruct_system
from lfscan_cli.world.grid import World


def _case(rate=0.8, stability="D", m=2500, seed=0):
    occ = np.zeros((20, 20, 8), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0)
    cfg = GasConfig(
        sources=(SourceConfig(40.0, 12.0, 1.0, rate),),
        wind=WindConfig(speed_mps=3.0, from_deg=270.0, stability=stability),
        seed=seed,
    )
    plume = Plume(cfg, w)
    rng = np.random.default_rng(seed)
    free = np.argwhere(~w.occupied)
    pick = free[rng.integers(0, len(free), 2 * m)]
    a = (pick + rng.uniform(0, 1, pick.shape)) * 4.0
    ang = rng.integers(0, 8, len(a)) * np.pi / 4
    b = a + 12.0 * np.c_[np.cos(ang), np.sin(ang), np.zeros(len(a))]
    y, ok = BeamSimulator(plume, w).measure(None, a, b)
    return w, cfg, plume, build_system_local(a[ok][:m], b[ok][:m], y[ok][:m], w)


def test_inversion_recovers_position_and_rate():
    w, cfg, plume, system = _case()
    fc = FluxConfig(grid_step_vox=2, search_heights_m=(1.0,))
    r = invert_source(system, w, cfg, cfg.wind, stability="D", cfg=fc)
    assert r["emission_g_s"] == pytest.approx(0.8, rel=0.1)
    assert r["source_north_m"] == pytest.approx(40.0, abs=4.0)
    assert r["source_east_m"] == pytest.approx(12.0, abs=4.0)
    lo, hi = r["ci95_g_s"]
    assert lo < r["emission_g_s"] < hi
    assert r["background_ppm"] == pytest.approx(1.9, abs=0.02)


def test_mass_balance_through_downwind_slabs():
    w, cfg, plume, system = _case(rate=2.0)
    rec = reconstruct_system(system, w)
    r = mass_balance(rec, w, cfg.wind, plume.ppm_per_g_m3)
    assert r["slabs_used"] >= 5
    assert r["emission_g_s"] == pytest.approx(2.0, rel=0.3)
    # Upwind of the source (east < 12 m for a west wind) nothing flows.
    dist, flux, _ = slab_fluxes(rec, w, cfg.wind, plume.ppm_per_g_m3)
    assert np.abs(flux[dist < 10.0]).max() < 0.05 * 2.0


def test_no_wind_is_refused():
    with pytest.raises(ValueError, match="speed_mps"):
        WindConfig(speed_mps=0.0)
    bad = WindConfig()
    object.__setattr__(bad, "speed_mps", 0.0)
    with pytest.raises(GasError, match="wind speed"):
        check_wind(bad)


def test_fitted_class_among_cde_and_block_bootstrap_interval():
    from lfscan_cli.gas.flux import FluxConfig

    w, cfg, plume, system = _case(rate=1.5, stability="E", m=800, seed=2)
    fc = FluxConfig(fit_stabilities="CDE", search_heights_m=(1.0,), bootstrap=200, grid_step_vox=3, starts=2)
    r = invert_source(system, w, cfg, cfg.wind, cfg=fc)
    assert r["stability"] == "E" and set(r["class_fits"]) == set("CDE")
    assert r["emission_g_s"] == pytest.approx(1.5, rel=0.15)
    lo, hi = r["ci95_g_s"]
    assert lo <= 1.5 <= hi and hi - lo < 1.5  # covers the truth, and says something
    assert sum(r["stability_share"].values()) == pytest.approx(1.0)


def test_gaussian_kernel_is_the_plume_and_meander_conserves_the_flux():
    from lfscan_cli.gas.plume import gaussian_ppm, wind_row

    cfg = GasConfig(
        sources=(SourceConfig(0.0, 0.0, 2.0, 1.3),),
        wind=WindConfig(speed_mps=4.0, from_deg=200.0, stability="C"),
    )
    p = Plume(cfg)
    rng = np.random.default_rng(0)
    n, e, u = rng.uniform(-80, 80, (3, 500))
    u = np.abs(u) / 4
    src = np.array([[[0.0, 0.0, 0.0, 2.0, 1.3, p.transport_speed_mps[0]]]])
    k = dict(s0sq=cfg.source_sigma_m**2, ppm_per_g_m3=cfg.ppm_per_g_m3)
    got = gaussian_ppm(src, wind_row(cfg.wind)[None], n[None], e[None], u[None], **k)[0]
    np.testing.assert_allclose(got, p.excess_ppm(n, e, u), rtol=1e-12, atol=1e-15)
    # The meandering mean plume is wider but carries the same flux through a plane 60 m downwind.
    wn, we = -np.cos(np.radians(200.0)), -np.sin(np.radians(200.0))
    yy, zz = np.meshgrid(np.linspace(-60, 60, 601), np.linspace(0, 60, 301), indexing="ij")
    pn, pe = 60 * wn - yy * we, 60 * we + yy * wn
    for theta in (0.0, 0.15):
        c = gaussian_ppm(
            src,
            wind_row(cfg.wind)[None],
            pn.reshape(1, -1),
            pe.reshape(1, -1),
            zz.reshape(1, -1),
            sigma_theta_rad=np.array([theta]),
            **k,
        )[0]
        from scipy.integrate import trapezoid

        c = c.reshape(yy.shape)
        flux = trapezoid(trapezoid(c, dx=0.2, axis=1), dx=0.2) * p.transport_speed_mps[0] / cfg.ppm_per_g_m3
        assert flux == pytest.approx(1.3, rel=0.01)


def test_mass_balance_reports_and_corrects_the_unsampled_cross_section():
    from lfscan_cli.gas.flux import model_field

    w, cfg, plume, system = _case(rate=2.0)
    # Keep only beams in a 12 m band across the (west) wind around the plume's axis (north 40 m): the
    # flanks of the cross-sections go unsampled.
    n = np.stack([system.leader_m[:, 0], system.follower_m[:, 0]])
    low = (n.min(axis=0) > 34.0) & (n.max(axis=0) < 46.0)
    sub = build_system_local(system.leader_m[low], system.follower_m[low], system.y_ppm_m[low], w)
    rec = reconstruct_system(sub, w)
    inv = {
        "stability": "D",
        "source_north_m": 40.0,
        "source_east_m": 12.0,
        "source_height_m": 1.0,
        "emission_g_s": 1.0,
        "meander_deg": 0.0,
    }  # the plume's shape; its rate does not enter the correction
    model = model_field(inv, w, cfg, cfg.wind)
    r = mass_balance(rec, w, cfg.wind, plume.ppm_per_g_m3, model_ppm=model)
    assert 0.0 < r["sampled_flux_share"] < 1.0
    assert r["emission_g_s"] == pytest.approx(2.0, rel=0.3)


def test_mass_balance_of_the_true_field_is_the_rate():
    """The flux of the true (voxel-mean) plume through the downwind sections is the emission: the old
    mass balance took the wind at each voxel's height (2 m up for the ground layer: 0.79 of the speed
    that carries the plume) and gave 0.8 x the rate here (1.61 g/s of 2). ~1 s."""
    from lfscan_cli.gas.flux import _mass_balance_point
    from lfscan_cli.gas.plume import voxel_mean_excess_ppm

    w, cfg, plume, system = _case(rate=2.0)
    rec = reconstruct_system(system, w)
    true = voxel_mean_excess_ppm(plume, w, points=3)
    dist, flux, _ = slab_fluxes(rec, w, cfg.wind, plume.ppm_per_g_m3, field=true)
    down = dist > 30.0  # 18 m and more downwind of the source (east 12 m, wind from the west)
    assert np.median(flux[down]) == pytest.approx(2.0, rel=0.05)
    # The section holding the field's peak counts (it was left out: slab centres vs the peak voxel's).
    _, sel, d, *_ = _mass_balance_point(rec, w, cfg.wind, plume.ppm_per_g_m3, FluxConfig())
    pk = np.unravel_index(int(np.argmax(rec.excess_ppm)), w.shape)
    assert abs(d[sel].min() - (pk[1] + 0.5) * w.voxel_m) < w.voxel_m


def test_headline_estimate_says_its_method_and_widens_the_bootstrap_interval():
    """estimate_emission on a well-sampled plume: with the `auto` headline the model-based mass balance
    is the headline, near the rate, its interval the bootstrap's widened by the model error (and
    holding the truth); the default headline is the inversion, the same fit's rate. ~6 s."""
    from lfscan_cli.gas.flux import estimate_emission

    w, cfg, plume, system = _case(rate=2.0)
    kw = dict(grid_step_vox=2, search_heights_m=(1.0,), fit_stabilities="CDE", bootstrap=200)
    default = estimate_emission(system, w, cfg, cfg.wind, cfg=FluxConfig(**kw))
    assert default["method"] == "inversion"
    assert default["emission_g_s"] == default["inversion"]["emission_g_s"]
    assert default["ci95_g_s"] == default["inversion"]["ci95_g_s"]
    assert default["emission_g_s"] == pytest.approx(2.0, rel=0.2)
    fc = FluxConfig(**kw, headline="auto")
    est = estimate_emission(system, w, cfg, cfg.wind, cfg=fc)
    assert est["method"] == "model_mass_balance"
    assert est["model_mass_balance"]["sampled_flux_share"] >= fc.combine_min_share
    assert est["emission_g_s"] == pytest.approx(2.0, rel=0.2)
    inv = est["inversion"]
    b_lo, b_hi = inv["ci95_bootstrap_g_s"]
    lo, hi = inv["ci95_g_s"]
    assert lo < b_lo and hi > b_hi
    # each side at least the model error's 1.96 sigma in log space
    assert np.log(hi / inv["emission_g_s"]) >= 1.95 * fc.model_error_rel
    lo, hi = est["ci95_g_s"]
    assert lo < 2.0 < hi


def test_debiased_field_recovers_the_mass_the_l1_term_shrinks():
    """A weakly sampled plume (0.2 g/s, 1,000 beams): the L1 term shrinks the field's mass (0.73 of the
    truth's on the crossed voxels); refitting its active set without it lifts the mass towards the
    truth's (1.06), keeps the background and the zeros. (With dense beams it can overshoot: 2,500
    beams of 0.1 g/s go 0.87 -> 1.27.) Real plume and beams; ~1 s."""
    from lfscan_cli.gas.plume import voxel_mean_excess_ppm
    from lfscan_cli.gas.reconstruct import debiased, truth_metrics

    w, cfg, plume, system = _case(rate=0.2, m=1000)
    rec = reconstruct_system(system, w)
    deb = debiased(rec, w)
    true = voxel_mean_excess_ppm(plume, w, points=3)
    m0 = truth_metrics(rec, true, w.voxel_m, plume.ppm_per_g_m3)["mass_recovery"]
    m1 = truth_metrics(deb, true, w.voxel_m, plume.ppm_per_g_m3)["mass_recovery"]
    assert m0 < m1 and abs(m1 - 1.0) < abs(m0 - 1.0)
    assert deb.background_ppm == rec.background_ppm
    assert np.all(deb.excess_ppm[rec.excess_ppm == 0] == 0)


def test_interval_calibration_picks_the_smallest_model_error_covering_95_percent(capsys):
    """benchmarks/gas_targets.py --table-from ROWS --calibrate: the headline's intervals recomputed from
    saved rows with the estimator's own rule. 40 rows, bootstrap +-5 %, the truth off by log errors
    spread 0..0.5 evenly: a model error s covers a row when its 95 % interval (log half-width
    hypot(0.049, 1.96 s)) reaches the error. Instant."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from gas_targets import CALIBRATION_GRID, print_calibration

    errs = np.linspace(0.0, 0.5, 40)
    rows = [
        {"case": i, "policy": "p", "rate_g_s": float(np.exp(e)), "emission_g_s": 1.0, "inversion_g_s": 1.0,
         "inversion_ci95_bootstrap_g_s": [0.95, 1.05]}
        for i, e in enumerate(errs)
    ]  # fmt: skip
    rows.append({"case": 99, "policy": "p", "error": "no beam passes through the plume"})
    s = print_calibration(rows)
    half = [np.hypot(np.log(1.05), 1.959964 * v) for v in CALIBRATION_GRID]
    want = next(v for v, h in zip(CALIBRATION_GRID, half, strict=True) if np.mean(errs <= h) >= 0.95)
    assert s == want == 0.25
    assert "over 40 crossed rows" in capsys.readouterr().out


def test_headline_setting_is_checked():
    """FluxConfig.headline takes inversion or auto; anything else is a one-line config error."""
    from lfscan_cli.errors import ConfigError

    assert FluxConfig().headline == "inversion"
    with pytest.raises(ConfigError, match="headline"):
        FluxConfig(headline="best")


def test_direction_offset_is_fitted_when_the_campaign_wind_is_turned():
    """The plume blew from 275 deg while the met station said 270: the fit finds the turn (and the source
    stays where it is) instead of moving the source across the wind to make up for it."""
    import dataclasses

    occ = np.zeros((24, 24, 8), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0)
    true_cfg = GasConfig(
        sources=(SourceConfig(48.0, 10.0, 1.0, 1.2),),
        wind=WindConfig(speed_mps=3.0, from_deg=275.0, stability="D"),
        seed=3,
    )
    rng = np.random.default_rng(3)
    free = np.argwhere(~w.occupied)
    pick = free[rng.integers(0, len(free), 6000)]
    a = (pick + rng.uniform(0, 1, pick.shape)) * 4.0
    ang = rng.integers(0, 8, len(a)) * np.pi / 4
    b = a + 12.0 * np.c_[np.cos(ang), np.sin(ang), np.zeros(len(a))]
    y, ok = BeamSimulator(Plume(true_cfg, w), w).measure(None, a, b)
    system = build_system_local(a[ok][:3000], b[ok][:3000], y[ok][:3000], w)
    given = dataclasses.replace(true_cfg.wind, from_deg=270.0)
    fc = FluxConfig(search_heights_m=(1.0,), bootstrap=100)
    r = invert_source(system, w, true_cfg, given, stability="D", cfg=fc)
    assert r["direction_offset_deg"] == pytest.approx(5.0, abs=1.5)
    assert r["source_north_m"] == pytest.approx(48.0, abs=2.0)
    assert r["source_east_m"] == pytest.approx(10.0, abs=3.0)
    assert r["emission_g_s"] == pytest.approx(1.2, rel=0.1)
    fixed = invert_source(
        system, w, true_cfg, given, stability="D", cfg=dataclasses.replace(fc, fit_direction=False)
    )
    assert fixed["direction_offset_deg"] == pytest.approx(0.0, abs=1e-6)
    assert fixed["residual_rms_ppm_m"] > 1.5 * r["residual_rms_ppm_m"]
    # A station that is right: the prior keeps the offset near 0.
    same = invert_source(system, w, true_cfg, true_cfg.wind, stability="D", cfg=fc)
    assert abs(same["direction_offset_deg"]) < 0.5


def test_a_station_record_turns_each_beam_to_its_moment_of_wind():
    """A plume meandering 10 deg (60 s): with the station's record (1 Hz, 3 deg gusts) each beam is
    integrated through the plume of its moment, and the fit's residual falls to the noise's scale
    (the widened mean plume cannot follow a swing); the source and rate come out right."""
    import dataclasses

    from lfscan_cli.gas.config import TurbulenceConfig
    from lfscan_cli.gas.flux import record_wander
    from lfscan_cli.gas.windfile import simulated_station

    occ = np.zeros((24, 24, 8), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0)
    cfg = GasConfig(
        sources=(SourceConfig(48.0, 10.0, 1.0, 1.2),),
        wind=WindConfig(speed_mps=3.0, from_deg=270.0, stability="D"),
        turbulence=TurbulenceConfig(meander_deg=10.0, meander_tau_s=60.0, puff_rel=0.0),
        seed=5,
    )
    plume = Plume(cfg, w)
    rng = np.random.default_rng(5)
    free = np.argwhere(~w.occupied)
    pick = free[rng.integers(0, len(free), 6000)]
    a = (pick + rng.uniform(0, 1, pick.shape)) * 4.0
    ang = rng.integers(0, 8, len(a)) * np.pi / 4
    b = a + 12.0 * np.c_[np.cos(ang), np.sin(ang), np.zeros(len(a))]
    t = 1.7e9 + np.sort(rng.uniform(0.0, 900.0, len(a)))
    y, ok = BeamSimulator(plume, w).measure(t, a, b)
    system = build_system_local(a[ok][:3000], b[ok][:3000], y[ok][:3000], w, t_s=t[ok][:3000])
    station = simulated_station(plume, np.arange(1.7e9 - 30, 1.7e9 + 930, 1.0), np.random.default_rng(1))
    fc = FluxConfig(search_heights_m=(1.0,), bootstrap=100)
    mean_only = invert_source(system, w, cfg, cfg.wind, stability="D", cfg=fc)
    rec = invert_source(
        system, w, cfg, cfg.wind, stability="D", cfg=fc, **record_wander(station, system, cfg.wind, fc)
    )
    assert rec["wind_record"] and not mean_only["wind_record"]
    assert len(rec["wander_series_deg"]) == 24
    assert rec["source_north_m"] == pytest.approx(48.0, abs=2.0)
    assert rec["source_east_m"] == pytest.approx(10.0, abs=2.0)
    assert rec["emission_g_s"] == pytest.approx(1.2, rel=0.1)
    assert rec["residual_rms_ppm_m"] < 0.5 * mean_only["residual_rms_ppm_m"]
    # A record that does not cover the beams is refused, not extrapolated.
    late = dataclasses.replace(station, t_unix_s=station.t_unix_s + 2000.0)
    with pytest.raises(GasError, match="does not cover"):
        record_wander(late, system, cfg.wind, fc)


@pytest.mark.slow
def test_a_narrow_ground_plume_is_found_with_a_station_record():
    """Dev campaign 1016 of benchmarks/gas_targets.py (a 0.28 g/s ground release in a 6 m/s wind, class
    D; the survey's 3 sorties, 4,405 beams; the station's record): its plume is narrower than two
    ground columns near the source. The refinement used to fit the rate and the background to its
    rows only (mostly beams in the plume): the background took the plume's part, every start's rate
    came out at 0 where the residual is flat, and the fit stayed 10 m off at -72 %, correlation 0.68.
    Rate and background now come from every beam and the grid with a record takes every column:
    the source within 3 m, the rate within 20 %, the model-based field's correlation >= 0.8
    (measured 1.7 m, +2 %, 0.95). A real flight of the survey policy and real beams; ~15 s."""
    gt, world, gas, beams = _survey_campaign(1016)
    r = gt.evaluate_case(beams, gas, world, wind_record=gt.station_record(gas, world, beams.t_unix_s))
    assert r["source_offset_m"] < 3.0
    assert abs(r["emission_err"]) < 0.2
    assert r["correlation"] >= 0.8


@pytest.mark.slow
def test_a_vent_stacks_release_is_found_with_and_without_its_height():
    """Dev campaign 1003 of benchmarks/gas_targets.py with its release raised to an 8 m vent stack
    (`--release-height-m 8`; the survey's 3 sorties, the station's record). Session 9's search tried
    heights of 0.5-3 m only and fitted this plume as a ground release 7.5 m upwind at -52 %,
    correlation 0.65. The search now tries up to 10 m (measured +9 %, 0.98); told the height
    (`FluxConfig.source_height_m`, `gas flux --source-height-m`) the fit holds it (+8 %, 0.8 m off,
    0.98). Both: the source within 3 m, the rate within 20 %, correlation >= 0.8. A real flight of
    the survey policy and real beams; ~20 s."""
    gt, world, gas, beams = _survey_campaign(1003, release_height_m=8.0)
    record = gt.station_record(gas, world, beams.t_unix_s)
    for given in (None, 8.0):
        r = gt.evaluate_case(beams, gas, world, wind_record=record, source_height_m=given)
        if given is not None:
            assert r["source_height_fit_m"] == pytest.approx(8.0, abs=1e-6)
        assert r["source_offset_m"] < 3.0, given
        assert abs(r["emission_err"]) < 0.2, given
        assert r["correlation"] >= 0.8, given


def _survey_campaign(k: int, release_height_m: float | None = None):
    """(gas_targets, world, plume, beams) of benchmarks/gas_targets.py's case k flown by the survey
    policy: 3 sorties, the release raised to `release_height_m` when given."""
    import dataclasses
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import gas_targets as gt

    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.world.grid import generate_world

    env_config = load_policy(gt.REPO / "policies" / "default").env_config
    world = generate_world(env_config.world, int(1e9) + k)
    gas = gt.make_case(k, world)
    if release_height_m is not None:
        src = dataclasses.replace(gas.sources[0], height_m=release_height_m)
        gas = dataclasses.replace(gas, sources=(src,))
    pol = gt.load_policy_by_name("plume-survey", env_config, gas)
    t, lead, fol = gt.fly_campaign(
        pol,
        gt.campaign_env_config(pol, env_config, gas),
        world,
        sorties=3,
        seed=k,
        speed_mps=4.0,
        rate_hz=5.0,
        t0=1.7e9 + k * 1e5,
    )
    return gt, world, gas, gt.simulate_beams(gas, world, t, lead, fol)
