"""Emission rate from beams: mass balance through downwind cross-sections, and a source inversion.

Mass balance (the flux-plane method of UAV campaigns such as Fosco et al., Methane 2025, with the
reconstructed field as the interpolation of the plane): the world's voxels are binned into slabs one
voxel thick across the wind; the flux through slab k is

    F_k = sum over its observed voxels of u(z) * excess * V / (ppm_per_g_m3 * voxel_m)   [g/s]

with u(z) the power-law wind at the voxel's height above its column's ground. The emission is the
median F_k over the slabs downwind of the field's peak whose reconstructed share (the support: voxels
crossed by beams and their neighbours) of free voxels is at least half the best slab's; its 95 %
interval is a bootstrap over those slabs (their spread; neighbouring slabs are not independent, so it
is optimistic).

Source inversion: y_i = b L_i + q G_i(n, e, h) + noise with G_i the beam integral of a unit-rate steady
plume (the given wind, a stability class given or chosen by the fit) from a source at (n, e) and h m
above the ground there. q >= 0 and b are linear (solved exactly for each position); the position is
found by a grid search over the world's ground columns then refined by least squares (all beams,
adaptive integrals). The 95 % interval of q is from the linearised least-squares covariance of
(n, e, h, q, b) with the residual variance: it knows the noise and the fit, not model error such as
meandering, which the target table measures instead.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.errors import GasError
from lfscan_cli.gas.config import STABILITY_CLASSES, GasConfig, SourceConfig, WindConfig
from lfscan_cli.gas.plume import Plume, wind_to_unit
from lfscan_cli.gas.reconstruct import (
    BeamSystem,
    Reconstruction,
)


@dataclass
class FluxConfig:
    """Settings of the emission estimates."""

    TABLE: ClassVar[str] = "flux"

    bootstrap: int = setting(1000, ge=0, le=100_000)
    """Bootstrap resamples of the cross-sections for the mass-balance interval (0 = none)."""
    min_coverage_rel: float = setting(0.5, gt=0.0, le=1.0)
    """A slab counts when its reconstructed share is at least this fraction of the best slab's."""
    grid_step_vox: int = setting(2, ge=1, le=64)
    """Source search grid: every this many ground columns along north and east."""
    search_heights_m: tuple[float, ...] = setting((0.5, 3.0), ge=0.0, le=500.0)
    """Source heights above ground tried in the grid search, metres."""
    search_beams: int = setting(400, ge=10, le=1_000_000)
    """Beams used in the grid search (the strongest half and an even spread of the rest)."""
    seed: int = setting(0, ge=0, le=2**63 - 1)
    """Seed of the bootstrap."""

    def __post_init__(self) -> None:
        check(self)
        if not self.search_heights_m:
            raise invalid(self, "search_heights_m", "must hold at least one height")


def check_wind(wind: WindConfig) -> None:
    if not (math.isfinite(wind.speed_mps) and wind.speed_mps > 0):
        raise GasError("wind speed must be > 0 m/s: a mass balance and a plume need wind")


# --- mass balance -----------------------------------------------------------------------------------


def slab_fluxes(
    rec: Reconstruction, world, wind: WindConfig, ppm_per_g_m3: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance_m (K,) of each slab's centre along the wind, flux_g_s (K,), observed share (K,))."""
    vm = world.voxel_m
    shape = world.shape
    wn, we = wind_to_unit(wind.from_deg)
    free = ~world.occupied
    idx = np.argwhere(free)
    cn = (idx[:, 0] + 0.5) * vm
    ce = (idx[:, 1] + 0.5) * vm
    s = cn * wn + ce * we
    k = np.floor((s - s.min()) / vm).astype(np.int64)
    ground = world.ground_top_vox()[idx[:, 0], idx[:, 1]]
    height = (idx[:, 2] - ground + 0.5) * vm
    u = wind.speed_at(np.maximum(height, 0.5))
    x = rec.excess_ppm[free]
    obs = rec.support[free]
    nk = int(k.max()) + 1
    flux = np.bincount(k, weights=u * x * vm**3 / (ppm_per_g_m3 * vm), minlength=nk)
    share = np.bincount(k, weights=obs.astype(float), minlength=nk) / np.maximum(
        np.bincount(k, minlength=nk), 1
    )
    dist = s.min() + (np.arange(nk) + 0.5) * vm
    del shape
    return dist, flux, share


def _mass_balance_point(rec: Reconstruction, world, wind: WindConfig, ppm_per_g_m3: float, cfg: FluxConfig):
    dist, flux, share = slab_fluxes(rec, world, wind, ppm_per_g_m3)
    wn, we = wind_to_unit(wind.from_deg)
    pk = np.unravel_index(int(np.argmax(rec.excess_ppm)), world.shape)
    s_peak = (pk[0] + 0.5) * world.voxel_m * wn + (pk[1] + 0.5) * world.voxel_m * we
    down = dist >= s_peak
    if not down.any() or share[down].max() <= 0:
        return float("nan"), np.zeros(0, dtype=np.int64), dist, flux, share
    sel = np.nonzero(down & (share >= cfg.min_coverage_rel * share[down].max()))[0]
    return float(np.median(flux[sel])), sel, dist, flux, share


def mass_balance(
    rec: Reconstruction,
    world,
    wind: WindConfig,
    ppm_per_g_m3: float,
    cfg: FluxConfig | None = None,
) -> dict:
    """Mass-balance emission (see the module docstring): emission_g_s, ci95_g_s, slabs used."""
    check_wind(wind)
    cfg = cfg or FluxConfig()
    q, sel, dist, flux, share = _mass_balance_point(rec, world, wind, ppm_per_g_m3, cfg)
    ci: list[float | None] = [None, None]
    if cfg.bootstrap and len(sel) >= 3:
        rng = np.random.default_rng([cfg.seed, 0xF1])
        f = flux[sel]
        boots = np.median(f[rng.integers(0, len(f), (cfg.bootstrap, len(f)))], axis=1)
        ci = [float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))]
    return {
        "method": "mass_balance",
        "emission_g_s": q,
        "ci95_g_s": ci,
        "slabs_used": int(len(sel)),
        "slab_distance_m": [float(d) for d in dist[sel]],
        "slab_flux_g_s": [float(f) for f in flux[sel]],
        "slab_observed_share": [float(s) for s in share[sel]],
    }


# --- source inversion -------------------------------------------------------------------------------


def _unit_plume(gas: GasConfig, wind: WindConfig, world, n_m: float, e_m: float, h_m: float) -> Plume:
    cfg = dataclasses.replace(
        gas,
        sources=(SourceConfig(north_m=n_m, east_m=e_m, height_m=h_m, rate_g_s=1.0),),
        wind=wind,
        turbulence=dataclasses.replace(gas.turbulence, meander_deg=0.0, puff_rel=0.0),
    )
    return Plume(cfg, world)


def _fixed_rule_integrals(
    plume: Plume, a: np.ndarray, b: np.ndarray, pieces: int = 4, points: int = 6
) -> np.ndarray:
    """Excess integrals (ppm*m) by a fixed composite Gauss-Legendre rule (the grid search's cheap version)."""
    gx, gw = np.polynomial.legendre.leggauss(points)
    s = ((np.arange(pieces)[:, None] + (gx[None, :] + 1) / 2) / pieces).ravel()
    w = np.tile(gw / 2 / pieces, pieces)
    p = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]
    f = plume.excess_ppm(p[..., 0], p[..., 1], p[..., 2])
    return (f @ w) * np.linalg.norm(b - a, axis=1)


def _linear_fit(G: np.ndarray, L: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """(q >= 0, b, rss) of y = b L + q G by least squares."""
    M = np.stack([L, G], axis=1)
    coef, *_ = np.linalg.lstsq(M, y, rcond=None)
    b, q = float(coef[0]), float(coef[1])
    if q < 0:
        q = 0.0
        b = float(L @ y / (L @ L))
    r = y - b * L - q * G
    return q, b, float(r @ r)


def invert_source(
    system: BeamSystem,
    world,
    gas: GasConfig,
    wind: WindConfig,
    *,
    stability: str | None = None,
    cfg: FluxConfig | None = None,
) -> dict:
    """Source position and rate by least squares on the plume model (see the module docstring)."""
    from scipy.optimize import least_squares

    from lfscan_cli.gas.beams import beam_excess_ppm_m

    check_wind(wind)
    cfg = cfg or FluxConfig()
    a, b, y, L = system.leader_m, system.follower_m, system.y_ppm_m, system.length_m
    # Grid-search beams: the strongest readings above the median background and an even spread of the rest.
    bg0 = float(np.median(y / L))
    ex = y - bg0 * L
    order = np.argsort(-ex)
    k = min(cfg.search_beams, len(y))
    top = order[: k // 2]
    rest = order[k // 2 :]
    spread = rest[np.linspace(0, len(rest) - 1, k - len(top)).astype(int)] if len(rest) else rest
    sb = np.unique(np.concatenate([top, spread]))
    x, yy, _ = world.shape
    vm = world.voxel_m
    ground = world.ground_top_vox()
    step = cfg.grid_step_vox
    classes = [stability] if stability else list(STABILITY_CLASSES)
    best = None
    for cls in classes:
        wcls = dataclasses.replace(wind, stability=cls)
        for i in range(step // 2, x, step):
            for j in range(step // 2, yy, step):
                if ground[i, j] >= world.shape[2]:
                    continue
                for h in cfg.search_heights_m:
                    pl = _unit_plume(gas, wcls, world, (i + 0.5) * vm, (j + 0.5) * vm, h)
                    G = _fixed_rule_integrals(pl, a[sb], b[sb])
                    q, bg, rss = _linear_fit(G, L[sb], y[sb])
                    if best is None or rss < best[0]:
                        best = (rss, cls, (i + 0.5) * vm, (j + 0.5) * vm, h)
    assert best is not None
    _, cls, n0, e0, h0 = best
    wcls = dataclasses.replace(wind, stability=cls)
    n_max, e_max = x * vm, yy * vm

    def G_all(p: np.ndarray) -> np.ndarray:
        n_m = float(np.clip(p[0], 0.0, n_max - 1e-6))
        e_m = float(np.clip(p[1], 0.0, e_max - 1e-6))
        pl = _unit_plume(gas, wcls, world, n_m, e_m, max(float(p[2]), 0.0))
        g, _ = beam_excess_ppm_m(pl, a, b, abs_tol_ppm_m=1e-4, rel_tol=1e-5)
        return g

    def resid(p: np.ndarray) -> np.ndarray:
        g = G_all(p)
        q, bg, _ = _linear_fit(g, L, y)
        return y - bg * L - q * g

    sol = least_squares(
        resid,
        np.array([n0, e0, h0]),
        bounds=([0.0, 0.0, 0.0], [n_max - 1e-6, e_max - 1e-6, 50.0]),
        x_scale=[vm, vm, 2.0],
        diff_step=1e-3,
        max_nfev=60,
    )
    p = sol.x
    g = G_all(p)
    q, bg, rss = _linear_fit(g, L, y)
    # Linearised covariance of (n, e, h, q, b) from the Jacobian of the full model.
    eps = np.array([0.05 * vm, 0.05 * vm, 0.1])
    cols = []
    for d in range(3):
        dp = np.zeros(3)
        dp[d] = eps[d]
        cols.append(q * (G_all(p + dp) - G_all(p - dp)) / (2 * eps[d]))
    J = np.stack(cols + [g, L], axis=1)
    dof = max(len(y) - 5, 1)
    sigma2 = rss / dof
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
        sd_q = float(math.sqrt(max(cov[3, 3], 0.0)))
    except np.linalg.LinAlgError:
        sd_q = float("nan")
    lat, lon, alt = _local_to_lla(world, p[0], p[1], _ground_m(world, p[0], p[1]) + p[2])
    return {
        "method": "inversion",
        "emission_g_s": q,
        "ci95_g_s": [max(q - 1.96 * sd_q, 0.0), q + 1.96 * sd_q] if math.isfinite(sd_q) else [None, None],
        "source_north_m": float(p[0]),
        "source_east_m": float(p[1]),
        "source_height_m": float(p[2]),
        "source_lla": [lat, lon, alt],
        "stability": cls,
        "background_ppm": bg,
        "residual_rms_ppm_m": float(math.sqrt(rss / len(y))),
    }


def _ground_m(world, n_m: float, e_m: float) -> float:
    i = int(np.clip(n_m // world.voxel_m, 0, world.shape[0] - 1))
    j = int(np.clip(e_m // world.voxel_m, 0, world.shape[1] - 1))
    return float(world.ground_top_vox()[i, j]) * world.voxel_m


def _local_to_lla(world, n_m: float, e_m: float, up_m: float) -> tuple[float, float, float]:
    import pymap3d

    lat0, lon0, alt0 = world.origin_lla
    lat, lon, alt = pymap3d.ned2geodetic(n_m, e_m, -up_m, lat0, lon0, alt0)
    return float(lat), float(lon), float(alt)
