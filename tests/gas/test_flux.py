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
