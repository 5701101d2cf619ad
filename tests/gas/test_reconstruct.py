"""Reconstruction: the solver against scipy.optimize.nnls on the same system, and plume recovery."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import nnls

from lfscan_cli.errors import GasError
from lfscan_cli.gas.beams import BeamSimulator
from lfscan_cli.gas.config import GasConfig, SourceConfig, WindConfig
from lfscan_cli.gas.plume import Plume, voxel_mean_excess_ppm
from lfscan_cli.gas.reconstruct import (
    ReconstructConfig,
    build_system_local,
    neighbour_differences,
    noise_estimate_ppm_m,
    reconstruct_system,
    regularisation_weights,
    solve_system,
    truth_metrics,
)
from lfscan_cli.world.grid import World


def _world(shape=(8, 8, 4), voxel_m=4.0) -> World:
    occ = np.zeros(shape, dtype=bool)
    occ[:, :, 0] = True
    occ[2, 5, :3] = True
    return World(occ, voxel_m)


def _beams(w: World, m: int, rng, length_m=12.0):
    free = np.argwhere(~w.occupied)
    pick = free[rng.integers(0, len(free), 3 * m)]
    a = (pick + rng.uniform(0.2, 0.8, pick.shape)) * w.voxel_m
    ang = rng.uniform(0, 2 * np.pi, len(a))
    b = a + length_m * np.c_[np.cos(ang), np.sin(ang), rng.normal(0, 0.1, len(a))]
    return a, b


def nnls_reference(system, config, shape):
    """The same objective solved by Lawson-Hanson NNLS on the dense stacked system (slow, obvious)."""
    A = system.A.toarray()
    n = A.shape[1]
    noise = config.noise_ppm_m or noise_estimate_ppm_m(system.y_ppm_m, system.length_m)
    lam_s, lam_d, lam_1 = regularisation_weights(system.A, config, noise)
    D = neighbour_differences(system.voxels, shape).toarray()
    M = np.block(
        [
            [A, system.length_m[:, None]],
            [np.sqrt(lam_s) * D, np.zeros((D.shape[0], 1))],
            [np.sqrt(lam_d) * np.eye(n), np.zeros((n, 1))],
        ]
    )
    rhs = np.concatenate([system.y_ppm_m, np.zeros(D.shape[0] + n)])
    # The L1 term is linear for x >= 0: fold it into the right-hand side (M^T d = M^T rhs - c).
    c = np.concatenate([np.full(n, lam_1), [0.0]])
    d = rhs - M @ np.linalg.solve(M.T @ M, c)
    z, _ = nnls(M, d, maxiter=50 * (n + 1))
    return z[:-1], z[-1]


def test_solver_agrees_with_nnls():
    w = _world()
    rng = np.random.default_rng(0)
    a, b = _beams(w, 150, rng)
    sys0 = build_system_local(a, b, np.zeros(len(a)), w)
    a, b = a[sys0.used], b[sys0.used]
    # A known blob plus background 1.9 ppm, measured through the exact linear model, plus noise.
    ijk = np.stack(np.unravel_index(sys0.voxels, w.shape), 1)
    x_true = 20.0 * np.exp(-np.sum((ijk - [4, 3, 1]) ** 2, axis=1) / 3.0)
    y = sys0.A @ x_true + 1.9 * sys0.length_m + rng.normal(0, 0.5, len(a))
    system = build_system_local(a, b, y, w)
    # The reference solves the objective with the background free (b >= 0 only): the solver's bound
    # on it (`background_tol_sigma`) is opened for the comparison.
    cfg = ReconstructConfig(
        smooth=0.3, damping=1e-3, sparsity_sigma=2.0, noise_ppm_m=0.5, background_tol_sigma=1e3
    )
    x, bg, _ = solve_system(system, cfg, w.shape)
    x_ref, bg_ref = nnls_reference(system, cfg, w.shape)
    assert bg == pytest.approx(bg_ref, abs=2e-3)
    np.testing.assert_allclose(x, x_ref, atol=2e-3 * x_ref.max())
    assert bg == pytest.approx(1.9, abs=0.3)  # 232 beams, a blob spanning much of the grid
    assert np.corrcoef(x, x_true)[0, 1] > 0.9


def test_plume_recovered_from_many_beams():
    w = _world((16, 16, 6))
    cfg = GasConfig(
        sources=(SourceConfig(10.0, 30.0, 1.0, 0.5),), wind=WindConfig(from_deg=200.0, speed_mps=3.0)
    )
    plume = Plume(cfg, w)
    sim = BeamSimulator(plume, w, seed=1)
    a, b = _beams(w, 3000, np.random.default_rng(1))
    y, ok = sim.measure(None, a, b)
    system = build_system_local(a[ok], b[ok], y[ok], w)
    rec = reconstruct_system(system, w)
    m = truth_metrics(rec, voxel_mean_excess_ppm(plume, w), w.voxel_m, plume.ppm_per_g_m3)
    assert rec.background_ppm == pytest.approx(1.9, abs=0.05)
    assert m["correlation"] > 0.85
    assert 0.7 < m["mass_recovery"] < 1.5
    assert rec.residual_rms_ppm_m < 0.03 * y[ok].max()  # voxel discretisation near the source dominates


def test_bad_beams_are_one_line_errors():
    w = _world()
    far = np.array([[500.0, 500.0, 10.0]])
    with pytest.raises(GasError, match="outside the world"):
        build_system_local(far, far + [10.0, 0.0, 0.0], np.array([30.0]), w)
    rng = np.random.default_rng(3)
    a, b = _beams(w, 200, rng)
    L = np.linalg.norm(b - a, axis=1)
    system = build_system_local(a, b, 1.9 * L + rng.normal(0, 1.0, len(L)), w)
    with pytest.raises(GasError, match="no beam passes through the plume"):
        reconstruct_system(system, w)


def test_a_beam_thousands_of_km_long_is_dropped_as_outside_without_tracing_it():
    """One bad latitude made a beam ~5,000 km long; tracing it took 22 GB. It is outside, cheaply."""
    import resource

    w = _world()
    rng = np.random.default_rng(4)
    a, b = _beams(w, 50, rng)
    b[0] = [-5.3e6, 10.0, 8.0]
    L = np.linalg.norm(b - a, axis=1)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    system = build_system_local(a, b, 1.9 * L, w)
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert grown_kib < 200_000
    rest = build_system_local(a[1:], b[1:], 1.9 * L[1:], w)
    assert system.beams_outside == rest.beams_outside + 1 and not system.used[0]
    assert (system.used[1:] == rest.used).all() and rest.used.any()
    assert (rest.A != system.A).nnz == 0


def test_differences_operator():
    shape = (3, 3, 2)
    vox = np.arange(18)
    D = neighbour_differences(vox, shape)
    # 3x3x2 grid: 2*3*2 + 3*2*2 + 3*3*1 = 33 face pairs, each row +1 -1.
    assert D.shape == (33, 18)
    assert np.all(np.asarray(D.sum(axis=1)).ravel() == 0)
    assert sp.issparse(D)


def test_model_based_reconstruction_keeps_a_right_prior_and_fills_the_gaps():

    occ = np.zeros((16, 16, 6), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0)
    cfg = GasConfig(
        sources=(SourceConfig(30.0, 8.0, 1.0, 1.0),), wind=WindConfig(speed_mps=3.0, from_deg=270.0)
    )
    true = voxel_mean_excess_ppm(Plume(cfg, w), w, points=3)
    rng = np.random.default_rng(0)
    a = rng.uniform([0, 0, 4], [64, 64, 12], (400, 3))
    b = a + [0.0, 12.0, 0.0]
    b[:, 1] = np.minimum(b[:, 1], 63.9)
    y = BeamSimulator(Plume(cfg, w), w).measure(None, a, b)[0]
    ok = np.isfinite(y)
    system = build_system_local(a[ok], b[ok], y[ok], w)
    rec = reconstruct_system(system, w, prior_ppm=true)
    free = ~w.occupied
    assert np.corrcoef(rec.excess_ppm[free], true[free])[0, 1] > 0.98
    np.testing.assert_array_equal(rec.excess_ppm[free & ~rec.support], true[free & ~rec.support])
    assert rec.background_ppm == pytest.approx(1.9, abs=0.05)


def test_an_altitude_of_1e308_m_is_outside_without_an_overflow_warning():
    """The fuzz suite found `gas flux` printing "overflow encountered in multiply" for one such cell."""
    import warnings

    w = _world()
    rng = np.random.default_rng(5)
    a, b = _beams(w, 30, rng)
    a[2, 2] = 1e308
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        system = build_system_local(a, b, np.full(len(a), 30.0), w)
    assert not system.used[2] and system.used.sum() >= 20


def test_background_from_the_beams_that_miss_a_plume_holding_most_beams():
    """A policy that seeks the plume keeps most beams in it: 95 % of 1,500 crosswind beams lie in a
    wide plume 44-64 m downwind of a 3 g/s vent, 5 % upwind of it. The median path average is 10.5
    ppm (background 1.9): the old estimate took it for the background and refused the beams ("no beam
    passes through the plume: all 1500 beams are within 1.4e+02 ppm*m of the background (10.5 ppm)").
    The background comes from the lowest cluster of path averages, the solve keeps it there. ~2 s."""
    occ = np.zeros((20, 20, 8), dtype=bool)
    occ[:, :, 0] = True
    w = World(occ, 4.0)
    cfg = GasConfig(
        sources=(SourceConfig(40.0, 12.0, 1.0, 3.0),),
        wind=WindConfig(speed_mps=4.0, from_deg=270.0, stability="C"),
    )
    plume = Plume(cfg, w)
    rng = np.random.default_rng(0)
    m = 1500
    e, h, n0 = rng.uniform(56, 76, m), rng.uniform(4.5, 9, m), rng.uniform(37, 43, m)
    a, b = np.c_[n0 - 6, e, h], np.c_[n0 + 6, e + rng.normal(0, 1, m), h]
    a[:75, 1] = b[:75, 1] = rng.uniform(1, 8, 75)  # upwind of the vent (east 12 m, wind from the west)
    y, ok = BeamSimulator(plume, w).measure(None, a, b)
    system = build_system_local(a[ok], b[ok], y[ok], w)
    assert np.median(system.y_ppm_m / system.length_m) > 8.0  # most beams are in the plume
    rec = reconstruct_system(system, w)
    assert rec.background_ppm == pytest.approx(1.9, abs=0.15)
    m_ = truth_metrics(rec, voxel_mean_excess_ppm(plume, w, points=3), w.voxel_m, plume.ppm_per_g_m3)
    assert m_["correlation"] > 0.75
    from lfscan_cli.gas.reconstruct import background_estimate

    bg, sigma = background_estimate(system.y_ppm_m, system.length_m)
    assert bg == pytest.approx(1.9, abs=0.1) and 0.5 < sigma < 3.0  # sensor: 1 ppm*m + 2 %
    # With no plume the estimate is the median of the beams, and zeros (below the floor) are left out.
    L = rng.uniform(10, 14, 500)
    yy = 1.9 * L + rng.normal(0, 1.0, 500)
    yy[:20] = 0.0
    bg0, s0 = background_estimate(yy, L)
    assert bg0 == pytest.approx(1.9, abs=0.02) and s0 == pytest.approx(1.0, rel=0.2)
