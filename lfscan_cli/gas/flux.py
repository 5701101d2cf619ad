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
above the ground there. q >= 0 and b are linear (solved exactly for each position, always against
every beam: the plume is evaluated only on the beams it can reach, 0 elsewhere); the position is
found by a grid search over the world's ground columns (every second one; every one with a
station's record) then refined by least squares, with the wind's wander (meander) and then an offset
of its mean direction from the given one (`fit_direction`: a met station's mean is not the mean over
the campaign's passes; a Gaussian prior of `direction_prior_deg` in units of one pass's residual
keeps it to what the beams insist on). The 95 % interval of q is a block bootstrap over 30 s passes
(linearised refits of (n, e, h, wander, direction offset, q, b), the class re-chosen in each),
widened by a calibrated model error (`model_error_rel`: meander, puffs, the class). With a met
station's record of the wind (`windfile`, `estimate_emission(wind_record=...)`) each beam is
integrated through the plume of the wind at its time instead (its end points turned about the source
by the record's smoothed wander), and the widening is not fitted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.errors import GasError
from lfscan_cli.gas.config import STABILITY_CLASSES, GasConfig, WindConfig
from lfscan_cli.gas.plume import wind_to_unit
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
    """Source search grid: every this many ground columns along north and east (without a record)."""
    record_grid_step_vox: int = setting(1, ge=1, le=64)
    """The grid's step with a station's wind record: the plumes of its moments are not widened by a
    fitted wander, and near a ground release their basin of low residual can be narrower than two
    columns (dev, 96 survey campaigns with a record: correlation >= 0.8 in 91 with every column, 89
    with every second; without a record every column gave lower residuals, not better rates:
    median error 13.5 % -> 15.5 %; `benchmarks/gas_search_dev9_*.jsonl`)."""
    search_heights_m: tuple[float, ...] = setting((0.5, 1.5, 3.0, 6.0, 10.0), ge=0.0, le=500.0)
    """Source heights above ground tried in the grid search, metres (the refinement frees the height).
    Up to 10 m since session 10: with 0.5-3 m only, an 8 m vent stack's release came out lower and
    farther upwind (dev, 48 survey campaigns with a record, the release raised to 8 m: median error
    11.6 % -> 6.6 %, correlation >= 0.8 in 36 -> 43 of 45 crossed); on the 96 ground releases the
    same 6.9 %, 90 against 91 (`benchmarks/gas_height_dev10_*.jsonl`)."""
    source_height_m: float | None = setting(None, ge=0.0, le=500.0)
    """The release's height above the ground when known (a vent stack, a tank hatch), metres: the
    search tries it alone and the fit holds it (None: `search_heights_m`, then fitted). An elevated
    release fitted as a ground one comes out lower and farther upwind, with its rate off."""
    search_beams: int = setting(400, ge=10, le=1_000_000)
    """Beams used in the grid search (the strongest half and an even spread of the rest)."""
    seed: int = setting(0, ge=0, le=2**63 - 1)
    """Seed of the bootstrap."""
    min_sampled_share: float = setting(0.2, gt=0.0, le=1.0)
    """With a model: a slab counts when the support holds at least this share of the model's flux."""
    fit_stabilities: str = "ABCDEF"
    """Pasquill-Gifford classes the inversion fits (each refined; the least residual wins) unless given."""
    starts: int = setting(3, ge=1, le=50)
    """Distinct grid cells refined per stability class (multi-start least squares)."""
    refine_nfev: int = setting(40, ge=1, le=10_000)
    """Most residual evaluations of one least-squares refinement."""
    refine_ftol: float = setting(1e-4, gt=0.0, le=1.0)
    """The refinement stops when the residual's relative decrease is below this."""
    fit_meander: bool = True
    """Fit the wind's direction wander (the mean plume widens by sigma_theta * x; Gifford 1959)."""
    meander_start_deg: float = setting(3.0, ge=0.0, le=45.0)
    """Wander the grid search assumes, degrees."""
    meander_max_deg: float = setting(20.0, ge=0.0, le=45.0)
    """Largest wander the fit allows, degrees."""
    fit_direction: bool = True
    """Fit an offset of the campaign's mean wind direction from the given one (a met station's mean
    is not the mean over the campaign's passes: the wander's slow part shifts it by degrees)."""
    direction_max_deg: float = setting(10.0, ge=0.0, le=45.0)
    """Largest direction offset the fit allows, degrees."""
    direction_prior_deg: float = setting(2.0, gt=0.0, le=45.0)
    """Standard deviation of the offset's prior, degrees (the slow wander's mean over a campaign)."""
    fit_meander_with_record: bool = False
    """With a station's wind record: fit the Gifford widening as well (the record resolves the wander
    the widening stands in for; on dev the record alone was the better)."""
    search_with_record: bool = True
    """With a station's record: the grid search and the starts' reach also see each beam in its
    moment's plume (else the mean wind's, and only the refinement turns the beams)."""
    record_smooth_s: float = setting(10.0, ge=0.0, le=3600.0)
    """A station's readings are averaged over this window before they turn the plume, seconds (single
    readings carry gusts the plume does not follow)."""
    ci_block_s: float = setting(30.0, gt=0.0, le=1e6)
    """Pass length of the block bootstrap, seconds (longer than the plume's puffs and a crossing)."""
    model_error_rel: float = setting(0.25, ge=0.0, le=5.0)
    """Model error (log std: meander, puffs, the class) added to the bootstrap's 95 % interval
    (calibrated: `benchmarks/gas_targets.py --table-from benchmarks/gas_calibration_dev_rows6.jsonl
    --calibrate`, 133 of 138 crossed dev campaigns with the inversion as the headline)."""
    headline: str = "inversion"
    """The reported estimate: `inversion`, or `auto` (the model-based mass balance when the beams'
    support holds `combine_min_share` of the fitted plume's flux, else the inversion; the headline of
    sessions 4-5). The inversion alone was the better on every dev set measured (README, Gas)."""
    combine_min_share: float = setting(0.5, ge=0.0, le=1.0)
    """`auto` headline: the model-based mass balance when the beams' support holds this share of the flux."""

    def __post_init__(self) -> None:
        check(self)
        if not self.search_heights_m:
            raise invalid(self, "search_heights_m", "must hold at least one height")
        if self.headline not in ("inversion", "auto"):
            raise invalid(self, "headline", f"must be inversion or auto, got {self.headline!r}")
        if not self.fit_stabilities or any(c not in STABILITY_CLASSES for c in self.fit_stabilities):
            raise invalid(self, "fit_stabilities", f"must be letters of A-F, got {self.fit_stabilities!r}")


def check_wind(wind: WindConfig) -> None:
    if not (math.isfinite(wind.speed_mps) and wind.speed_mps > 0):
        raise GasError("wind speed must be > 0 m/s: a mass balance and a plume need wind")


# --- mass balance -----------------------------------------------------------------------------------


def slab_fluxes(
    rec: Reconstruction,
    world,
    wind: WindConfig,
    ppm_per_g_m3: float,
    *,
    field=None,
    mask=None,
    min_wind_height_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(distance_m (K,) of each slab's centre along the wind, flux_g_s (K,), observed share (K,)).

    `field` (X, Y, Z) ppm and `mask` (X, Y, Z) bool replace the reconstruction's field and support
    (the flux of a model field, or of its part inside the support). The wind of a voxel is the power
    law at max(its height above the ground, `min_wind_height_m`; default the wind's
    `min_transport_height_m`: the speed the plume model carries a ground release with)."""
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
    floor = wind.min_transport_height_m if min_wind_height_m is None else min_wind_height_m
    u = wind.speed_at(np.maximum(height, max(floor, 0.5)))
    fld = rec.excess_ppm if field is None else field
    x = fld[free]
    if mask is not None:
        x = x * mask[free]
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
    # The slab holding the peak counts (slab centres are half a voxel from its edges).
    down = dist + 0.5 * world.voxel_m > s_peak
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
    *,
    model_ppm: np.ndarray | None = None,
    model_rate_g_s: float | None = None,
) -> dict:
    """Mass-balance emission (see the module docstring): emission_g_s, ci95_g_s, slabs used.

    `model_ppm` (X, Y, Z), a fitted plume (`model_field`): each slab's flux is divided by the share of
    the model's flux through that slab that lies inside the reconstructed support (what the beams
    can see); `sampled_flux_share` reports it and `emission_uncorrected_g_s` the plain sum. The
    correction takes the plume's shape from the model, not its rate."""
    check_wind(wind)
    cfg = cfg or FluxConfig()
    q, sel, dist, flux, share = _mass_balance_point(rec, world, wind, ppm_per_g_m3, cfg)
    raw_q = q
    sampled = None
    if model_ppm is not None and len(sel):
        _, m_in, _ = slab_fluxes(rec, world, wind, ppm_per_g_m3, field=model_ppm, mask=rec.support)
        if model_rate_g_s is not None and model_rate_g_s > 0:
            # Relative to what the model emits: also the part of the plume the terrain swallows (the
            # flat-ground plume runs into rising ground) and the part outside the free section.
            m_all = np.full_like(m_in, model_rate_g_s)
        else:
            _, m_all, _ = slab_fluxes(rec, world, wind, ppm_per_g_m3, field=model_ppm)
        sh = np.where(m_all > 0, m_in / np.where(m_all > 0, m_all, 1.0), 0.0)
        keep = sel[sh[sel] >= cfg.min_sampled_share]
        sampled = float(np.median(sh[sel]))
        if len(keep):
            # The median of the corrected sections weighted by their share: a section that sees a
            # sliver of the plume (far, lifted and diluted) counts less than one across its core.
            flux = flux.copy()
            flux[keep] = flux[keep] / sh[keep]
            sel = keep
            q = _weighted_median(flux[sel], sh[sel])
        else:
            q = float("nan")
    ci: list[float | None] = [None, None]
    if cfg.bootstrap and len(sel) >= 3:
        rng = np.random.default_rng([cfg.seed, 0xF1])
        pick = rng.integers(0, len(sel), (cfg.bootstrap, len(sel)))
        if sampled is not None:
            boots = np.array([_weighted_median(flux[sel][p], sh[sel][p]) for p in pick])
        else:
            boots = np.median(flux[sel][pick], axis=1)
        ci = [float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))]
    return {
        "method": "mass_balance",
        "emission_g_s": q,
        "emission_uncorrected_g_s": raw_q,
        "sampled_flux_share": sampled,
        "ci95_g_s": ci,
        "slabs_used": int(len(sel)),
        "slab_distance_m": [float(d) for d in dist[sel]],
        "slab_flux_g_s": [float(f) for f in flux[sel]],
        "slab_observed_share": [float(s) for s in share[sel]],
    }


def _weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(v)
    c = np.cumsum(w[o])
    return float(v[o][np.searchsorted(c, 0.5 * c[-1])])


# --- source inversion -------------------------------------------------------------------------------

_S0SQ_DEFAULT = 0.25


def _fixed_rule(pieces: int, points: int) -> tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes in [0, 1] of a segment and their weights."""
    gx, gw = np.polynomial.legendre.leggauss(points)
    s = ((np.arange(pieces)[:, None] + (gx[None, :] + 1) / 2) / pieces).ravel()
    return s, np.tile(gw / 2 / pieces, pieces)


def _turned(wrow: np.ndarray, delta_rad: float) -> np.ndarray:
    """A `wind_row` with the wind's FROM direction turned clockwise by `delta_rad` (its downwind unit
    (north, east) turned with it)."""
    if delta_rad == 0.0:
        return wrow
    c, s = math.cos(delta_rad), math.sin(delta_rad)
    out = wrow.copy()
    out[0], out[1] = c * wrow[0] - s * wrow[1], s * wrow[0] + c * wrow[1]
    return out


def _rotated(a: np.ndarray, n_m: float, e_m: float, delta_rad: np.ndarray) -> np.ndarray:
    """(M, 3) points `a` turned about the vertical through (n_m, e_m) by -delta_rad per point: the plume
    of a wind whose FROM direction is turned clockwise by delta_rad, seen in the unturned wind's frame."""
    c, s = np.cos(delta_rad), np.sin(delta_rad)
    dn, de = a[:, 0] - n_m, a[:, 1] - e_m
    out = a.copy()
    out[:, 0] = n_m + c * dn + s * de
    out[:, 1] = e_m - s * dn + c * de
    return out


def _sources(world, wind: WindConfig, n_m, e_m, h_m) -> np.ndarray:
    """(C, 1, 6) unit-rate candidate sources at local (n, e) and h m above the ground of their column."""
    n_m, e_m, h_m = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (n_m, e_m, h_m))
    x, y, _ = world.shape
    vm = world.voxel_m
    i = np.clip((n_m // vm).astype(np.int64), 0, x - 1)
    j = np.clip((e_m // vm).astype(np.int64), 0, y - 1)
    ground = world.ground_top_vox()[i, j] * vm
    us = wind.speed_at(np.maximum(h_m, wind.min_transport_height_m))
    src = np.stack([n_m, e_m, ground, h_m, np.ones_like(n_m), us], axis=1)
    return src[:, None, :]


def _integrals(
    gas: GasConfig,
    src: np.ndarray,
    wrow: np.ndarray,
    theta: np.ndarray,
    a,
    b,
    rule,
    chunk: int = 32,
    wander: np.ndarray | None = None,
) -> np.ndarray:
    """(C, M) beam integrals (ppm*m) of C candidate plumes over M beams by a fixed rule.

    `wander` (M,) radians: each beam is seen in the plume of its moment's wind, turned about each
    candidate's own source (`_rotated`, per candidate)."""
    from lfscan_cli.gas.plume import gaussian_ppm

    s, w = rule
    p = a[:, None, :] + s[None, :, None] * (b - a)[:, None, :]  # (M, P, 3)
    length = np.linalg.norm(b - a, axis=1)
    m, k = p.shape[:2]
    pn, pe, pu = (p[..., d].reshape(1, -1) for d in range(3))
    if wander is not None:
        cw, sw = (np.repeat(f(wander), k)[None] for f in (np.cos, np.sin))
    out = np.empty((len(src), m))
    for c0 in range(0, len(src), chunk):
        sl = slice(c0, c0 + chunk)
        kk = len(src[sl])
        qn, qe = np.broadcast_to(pn, (kk, pn.shape[1])), np.broadcast_to(pe, (kk, pe.shape[1]))
        if wander is not None:
            sn, se = src[sl, 0, 0:1], src[sl, 0, 1:2]
            dn, de = qn - sn, qe - se
            qn, qe = sn + cw * dn + sw * de, se - sw * dn + cw * de
        f = gaussian_ppm(
            src[sl],
            np.broadcast_to(wrow, (kk, len(wrow))),
            qn,
            qe,
            np.broadcast_to(pu, (kk, pu.shape[1])),
            s0sq=gas.source_sigma_m**2,
            ppm_per_g_m3=gas.ppm_per_g_m3,
            sigma_theta_rad=theta[sl],
        )
        out[sl] = (f.reshape(kk, m, k) @ w) * length
    return out


def _linear_fits(
    G: np.ndarray, L: np.ndarray, y: np.ndarray, totals: tuple[float, float, float] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q >= 0, b, rss) per row of G (C, M): least squares of y = b L + q G.

    `totals` (L.L, L.y, y.y) of a larger set of beams that holds these M: the fit is then to all of
    them, with G 0 on the others (without building G there)."""
    LL, Ly, yy = totals if totals is not None else (L @ L, L @ y, y @ y)
    # A candidate far off its beams' scale can overflow the normal equations: it is then no fit
    # (q = 0, residual of the background alone), not a warning.
    with np.errstate(over="ignore", invalid="ignore"):
        LG, GG, Gy = G @ L, np.einsum("cm,cm->c", G, G), G @ y
        det = LL * GG - LG * LG
        ok = np.isfinite(det) & np.isfinite(Gy) & (det > 1e-12 * LL * np.maximum(GG, 1e-300))
        q = np.where(ok, (LL * Gy - LG * Ly) / np.where(ok, det, 1.0), 0.0)
        b = np.where(ok, (GG * Ly - LG * Gy) / np.where(ok, det, 1.0), Ly / LL)
        neg = q < 0
        q = np.where(neg, 0.0, q)
        b = np.where(neg, Ly / LL, b)
        rss = yy - 2 * (b * Ly + q * Gy) + b * b * LL + 2 * b * q * LG + q * q * GG
        rss = np.where(ok & ~neg, rss, yy - Ly * Ly / LL)
    return q, b, np.maximum(np.nan_to_num(rss, nan=np.inf, posinf=np.inf), 0.0)


def _distinct_best(rss: np.ndarray, n_m: np.ndarray, e_m: np.ndarray, k: int, sep_m: float) -> list[int]:
    """Indices of the k lowest residuals whose positions are at least `sep_m` apart."""
    out: list[int] = []
    for i in np.argsort(rss):
        if all(math.hypot(n_m[i] - n_m[j], e_m[i] - e_m[j]) >= sep_m for j in out):
            out.append(int(i))
            if len(out) == k:
                break
    return out


def _noise(y: np.ndarray, L: np.ndarray) -> float:
    from lfscan_cli.gas.reconstruct import noise_estimate_ppm_m

    return max(noise_estimate_ppm_m(y, L), 1e-6)


def _blocks(system: BeamSystem, block_s: float) -> np.ndarray:
    """(M,) block id per beam: passes of `block_s` seconds (or of 50 beams when times are unknown)."""
    m = len(system.y_ppm_m)
    if system.t_s is None:
        return np.arange(m) // 50
    t = system.t_s
    _, ids = np.unique(np.floor((t - t.min()) / block_s).astype(np.int64), return_inverse=True)
    return ids


def invert_source(
    system: BeamSystem,
    world,
    gas: GasConfig,
    wind: WindConfig,
    *,
    stability: str | None = None,
    cfg: FluxConfig | None = None,
    wander_deg: np.ndarray | None = None,
    wander_series_deg: list[float] | None = None,
) -> dict:
    """Source position and rate by least squares on the plume model (see the module docstring).

    `wander_deg` (M,): per beam, the wind's FROM direction at its time minus the given mean (a met
    station's record, `windfile.WindRecord.wander_deg`): each beam is then integrated through the
    plume of that moment's wind, the Gifford widening is not fitted (`fit_meander_with_record`), and
    `wander_series_deg` (the wander at the times `model_field` averages over) is carried to the result."""
    from scipy.optimize import least_squares

    from lfscan_cli.gas.plume import wind_row

    check_wind(wind)
    cfg = cfg or FluxConfig()
    a, b, y, L = system.leader_m, system.follower_m, system.y_ppm_m, system.length_m
    # Grid-search beams: the strongest readings above the background (of the beams that miss the
    # plume: `reconstruct.background_estimate`) and an even spread of the rest.
    from lfscan_cli.gas.reconstruct import background_estimate

    bg0 = background_estimate(y, L)[0]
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
    step = cfg.grid_step_vox if wander_deg is None else cfg.record_grid_step_vox
    gi, gj = np.meshgrid(np.arange(step // 2, x, step), np.arange(step // 2, yy, step), indexing="ij")
    ok = ground[gi, gj] < world.shape[2]
    cn, ce = (gi[ok] + 0.5) * vm, (gj[ok] + 0.5) * vm
    held_h = cfg.source_height_m is not None
    heights = np.asarray([cfg.source_height_m] if held_h else cfg.search_heights_m, dtype=np.float64)
    cn, ce, ch = np.repeat(cn, len(heights)), np.repeat(ce, len(heights)), np.tile(heights, len(cn))
    wander = None if wander_deg is None else np.radians(np.asarray(wander_deg, dtype=np.float64))
    if wander is not None and wander.shape != y.shape:
        raise GasError(f"the wind record's wander has {wander.size} values for {y.size} beams")
    fit_meander = cfg.fit_meander and (wander is None or cfg.fit_meander_with_record)
    theta0 = math.radians(cfg.meander_start_deg) if fit_meander else 0.0
    classes = [stability] if stability else list(cfg.fit_stabilities)
    coarse, fine = _fixed_rule(4, 6), _fixed_rule(6, 4)
    # The refinement's beams: those reading above the noise and an even spread of the rest (the
    # Jacobian and the final fit use all beams).
    noise = _noise(y, L)
    strong = np.flatnonzero(ex > 3.0 * noise)
    weak = np.flatnonzero(ex <= 3.0 * noise)
    nw = min(len(weak), max(cfg.search_beams, len(strong)))
    rb = np.union1d(strong, weak[np.linspace(0, len(weak) - 1, nw).astype(int)] if nw else weak)
    n_max, e_max = x * vm - 1e-6, yy * vm - 1e-6
    blocks = _blocks(system, cfg.ci_block_s)
    free_dir = cfg.fit_direction and cfg.direction_max_deg > 0
    fits: dict[str, dict] = {}
    for cls in classes:
        wcls = dataclasses.replace(wind, stability=cls)
        wr = wind_row(wcls)
        G = _integrals(
            gas,
            _sources(world, wcls, cn, ce, ch),
            wr,
            np.full(len(cn), theta0),
            a[sb],
            b[sb],
            coarse,
            wander=None if wander is None or not cfg.search_with_record else wander[sb],
        )
        # The grid's rates and backgrounds are fitted to every beam, its plumes 0 off the search beams
        # (on those alone, half of them the strongest, the background takes the plume's part).
        _, _, rss = _linear_fits(G, L[sb], y[sb], totals=(L @ L, L @ y, y @ y))
        starts = _distinct_best(rss, cn, ce, cfg.starts, 2.0 * step * vm)

        def G_all(p: np.ndarray, rows=None, wcls=wcls, wr=wr) -> np.ndarray:
            src = _sources(
                world, wcls, min(max(p[0], 0.0), n_max), min(max(p[1], 0.0), e_max), max(p[2], 0.0)
            )
            aa, bb = (a, b) if rows is None else (a[rows], b[rows])
            if wander is not None:
                dw = wander if rows is None else wander[rows]
                pn, pe = min(max(p[0], 0.0), n_max), min(max(p[1], 0.0), e_max)
                aa, bb = _rotated(aa, pn, pe, dw), _rotated(bb, pn, pe, dw)
            return _integrals(gas, src, _turned(wr, p[4]), np.array([max(p[3], 0.0)]), aa, bb, fine)[0]

        # ... plus every beam that a start's plume reaches (its zeros say where the plume is not).
        Gs = _integrals(
            gas,
            _sources(world, wcls, cn[starts], ce[starts], ch[starts]),
            wr,
            np.full(len(starts), theta0),
            a,
            b,
            coarse,
            wander=None if wander is None or not cfg.search_with_record else wander,
        )
        qs, _, _ = _linear_fits(Gs, L, y)
        reach = np.flatnonzero((qs[:, None] * Gs > noise).any(axis=0))
        rows = np.union1d(rb, reach)

        def resid(p: np.ndarray, G_all=G_all, rows=rows) -> np.ndarray:
            # The plume is evaluated on the rows only (0 elsewhere), but the rate and the background
            # are fitted to every beam: on the rows alone (mostly beams in the plume) the background
            # takes the plume's part and the rate can come out at 0, where the residual is flat.
            g = np.zeros_like(y)
            g[rows] = G_all(p, rows)
            q, bg, _ = _linear_fits(g[None], L, y)
            return y - bg[0] * L - q[0] * g

        # The grid's starts are refined with the given direction; the direction offset is then freed
        # from the best of them (its prior keeps it to what the data insist on, see `direction_prior_deg`).
        fixed = 1e-9
        h_lo, h_hi = (heights[0], heights[0] + fixed) if held_h else (0.0, 50.0)
        lo = [0.0, 0.0, h_lo, 0.0, -fixed]
        hi = [n_max, e_max, h_hi, math.radians(cfg.meander_max_deg) if fit_meander else fixed, fixed]
        # Multi-start: the residual surface has local minima (puffs, meander), so the best few distinct
        # grid cells are each refined and the lowest residual kept.
        sols = []
        for c0 in starts:
            p0 = np.clip([cn[c0], ce[c0], ch[c0], theta0 if fit_meander else 0.0, 0.0], lo, hi)
            sols.append(
                least_squares(
                    resid,
                    p0,
                    bounds=(lo, hi),
                    x_scale=[vm, vm, 2.0, 0.05, 0.05],
                    diff_step=1e-3,
                    max_nfev=cfg.refine_nfev,
                    ftol=cfg.refine_ftol,
                )
            )
        p = min(sols, key=lambda r: r.cost).x
        if free_dir:
            r0 = resid(p)
            # The prior in the residual's units: the residual variance per independent pass (the
            # beams of a pass share their puffs), so the offset must pay like one more pass's worth.
            n_pass = max(len(np.unique(blocks)), 1)
            w = math.sqrt(float(r0 @ r0) / n_pass) / math.radians(cfg.direction_prior_deg)

            def resid_d(p: np.ndarray, resid=resid, w=w) -> np.ndarray:
                return np.append(resid(p), w * p[4])

            d_max = math.radians(cfg.direction_max_deg)
            sol = least_squares(
                resid_d,
                p,
                bounds=(lo[:4] + [-d_max], hi[:4] + [d_max]),
                x_scale=[vm, vm, 2.0, 0.05, 0.05],
                diff_step=1e-3,
                max_nfev=cfg.refine_nfev,
                ftol=cfg.refine_ftol,
            )
            if sol.cost < 0.5 * float(r0 @ r0):
                p = sol.x
        g = G_all(p)
        q, bg, rss_c = (float(v[0]) for v in _linear_fits(g[None], L, y))
        # Jacobian of the full model y ~ b L + q G(p) in (n, e, h, theta, delta, q, b) for the bootstrap.
        eps = np.array([0.05 * vm, 0.05 * vm, 0.1, 0.005, 0.005])
        cols = []
        for d in range(5):
            if (d == 2 and held_h) or (d == 3 and not fit_meander) or (d == 4 and not free_dir):
                cols.append(np.zeros_like(g))
                continue
            dp = np.zeros(5)
            dp[d] = eps[d]
            lo_d = np.maximum(p - dp, lo)
            cols.append(q * (G_all(p + dp) - G_all(lo_d)) / (p[d] + eps[d] - lo_d[d]))
        fits[cls] = {
            "p": p,
            "q": q,
            "b": bg,
            "rss": rss_c,
            "J": np.stack(cols + [g, L], axis=1),
            "r": y - bg * L - q * g,
        }
    best_cls = min(fits, key=lambda c: fits[c]["rss"])
    f = fits[best_cls]
    p, q, bg = f["p"], f["q"], f["b"]
    ci, chosen, bagged = _block_bootstrap(fits, blocks, cfg)
    lat, lon, alt = _local_to_lla(world, p[0], p[1], _ground_m(world, p[0], p[1]) + p[2])
    return {
        "method": "inversion",
        "emission_g_s": q,
        "ci95_g_s": ci,
        "ci_method": (
            f"block bootstrap over {cfg.ci_block_s:g} s passes ({cfg.bootstrap} resamples; linearised refit of "
            "position, meander, direction offset, rate and background; the stability class re-chosen in every "
            "resample)"
        ),
        "source_north_m": float(p[0]),
        "source_east_m": float(p[1]),
        "source_height_m": float(p[2]),
        "source_lla": [lat, lon, alt],
        "stability": best_cls,
        "stability_share": chosen,
        "bootstrap_median_g_s": bagged,
        "meander_deg": float(math.degrees(p[3])),
        "direction_offset_deg": float(math.degrees(p[4])),
        "wander_series_deg": None if wander is None else wander_series_deg,
        "wind_record": wander is not None,
        "class_fits": {c: {"emission_g_s": v["q"], "rss": v["rss"]} for c, v in fits.items()},
        "background_ppm": bg,
        "residual_rms_ppm_m": float(math.sqrt(f["rss"] / len(y))),
    }


def _block_bootstrap(fits: dict, blocks: np.ndarray, cfg: FluxConfig) -> tuple[list, dict, float | None]:
    """95 % interval of the rate by resampling passes: per resample and class, one Gauss-Newton step of
    the weighted least squares from the full-data fit (exact for the linear q, b; linearised in the
    position and meander), then the class of least weighted residual. Returns (ci, class shares, the
    resamples' median rate)."""
    nb = int(blocks.max()) + 1 if len(blocks) else 0
    if cfg.bootstrap == 0 or nb < 3:
        return [None, None], {}, None
    rng = np.random.default_rng([cfg.seed, 0xB007])
    counts = np.stack([np.bincount(rng.integers(0, nb, nb), minlength=nb) for _ in range(cfg.bootstrap)])
    qs, rs = [], []
    for v in fits.values():
        J, r = v["J"], v["r"]
        JJ = np.zeros((nb, J.shape[1], J.shape[1]))
        np.add.at(JJ, blocks, J[:, :, None] * J[:, None, :])
        Jr = np.zeros((nb, J.shape[1]))
        np.add.at(Jr, blocks, J * r[:, None])
        rr = np.bincount(blocks, weights=r * r, minlength=nb)
        A = np.einsum("bk,kij->bij", counts, JJ)
        g = counts @ Jr
        # Levenberg damping on the nonlinear parameters (position, meander): one undamped Gauss-Newton
        # step from an ill-conditioned fit jumps far beyond where the linearisation holds.
        diag = np.einsum("bii->bi", A)
        damp = np.zeros(J.shape[1])
        damp[:-2] = 0.1
        ridge = (diag * damp + 1e-12 * diag.sum(axis=1, keepdims=True))[:, :, None] * np.eye(J.shape[1])
        d = np.linalg.solve(A + ridge, g[..., None])[..., 0]
        rss = counts @ rr - 2 * np.einsum("bi,bi->b", d, g) + np.einsum("bi,bij,bj->b", d, A, d)
        qs.append(np.maximum(v["q"] + d[:, -2], 0.0))
        rs.append(rss)
    pick = np.argmin(np.stack(rs), axis=0)
    q = np.stack(qs)[pick, np.arange(len(pick))]
    names = list(fits)
    shares = {names[i]: float(np.mean(pick == i)) for i in range(len(names))}
    return [float(np.percentile(q, 2.5)), float(np.percentile(q, 97.5))], shares, float(np.median(q))


def model_field(inv: dict, world, gas: GasConfig, wind: WindConfig, *, points: int = 3) -> np.ndarray:
    """(X, Y, Z) voxel-mean excess (ppm) of the fitted plume of `invert_source` (0 in occupied voxels)."""
    from lfscan_cli.gas.plume import gaussian_ppm, wind_row

    wcls = dataclasses.replace(wind, stability=inv["stability"])
    src = _sources(world, wcls, inv["source_north_m"], inv["source_east_m"], inv["source_height_m"])
    src[:, :, 4] = inv["emission_g_s"]
    # With a station's record: the mean over the campaign of the plumes of its moments' winds.
    series = inv.get("wander_series_deg") or [0.0]
    offset_deg = inv.get("direction_offset_deg", 0.0)
    wrs = [_turned(wind_row(wcls), math.radians(offset_deg + d))[None] for d in series]
    theta = np.array([math.radians(inv.get("meander_deg", 0.0))])
    gx, gw = np.polynomial.legendre.leggauss(points)
    off, wts = (gx + 1.0) * 0.5, gw * 0.5
    free = ~world.occupied
    idx = np.argwhere(free)
    vm = world.voxel_m
    acc = np.zeros(len(idx))
    for i, oi in enumerate(off):
        for j, oj in enumerate(off):
            for k, ok in enumerate(off):
                pts = [((idx[:, d] + o) * vm)[None] for d, o in enumerate((oi, oj, ok))]
                for wr in wrs:
                    f = gaussian_ppm(
                        src,
                        wr,
                        *pts,
                        s0sq=gas.source_sigma_m**2,
                        ppm_per_g_m3=gas.ppm_per_g_m3,
                        sigma_theta_rad=theta,
                    )
                    acc += wts[i] * wts[j] * wts[k] * f[0] / len(wrs)
    field = np.zeros(world.shape)
    field[free] = acc
    return field


def _ground_m(world, n_m: float, e_m: float) -> float:
    i = int(np.clip(n_m // world.voxel_m, 0, world.shape[0] - 1))
    j = int(np.clip(e_m // world.voxel_m, 0, world.shape[1] - 1))
    return float(world.ground_top_vox()[i, j]) * world.voxel_m


def _local_to_lla(world, n_m: float, e_m: float, up_m: float) -> tuple[float, float, float]:
    import pymap3d

    lat0, lon0, alt0 = world.origin_lla
    lat, lon, alt = pymap3d.ned2geodetic(n_m, e_m, -up_m, lat0, lon0, alt0)
    return float(lat), float(lon), float(alt)


# --- the reported estimate ----------------------------------------------------------------------------


def estimate_emission(
    system: BeamSystem,
    world,
    gas: GasConfig,
    wind: WindConfig,
    *,
    stability: str | None = None,
    cfg: FluxConfig | None = None,
    rconfig=None,
    rec: Reconstruction | None = None,
    wind_record=None,
) -> dict:
    """Every emission estimate of a campaign's beams and the headline one.

    `wind_record` (a `windfile.WindRecord`, a met station's readings over the campaign): the inversion
    turns each beam's plume by the record's wander at its time (`invert_source(wander_deg=...)`).

    - `inversion`: `invert_source` (the plume model fitted to all beams).
    - `mass_balance`: the flux through the downwind cross-sections of the tomographic field (`rec`,
      reconstructed here when not given; refitted without the L1 shrinkage, `reconstruct.debiased`),
      corrected by the fitted plume's sampled share.
    - `model_mass_balance`: the same flux through the model-based field (the fitted plume as the prior,
      the beams correcting it where they reach: `reconstruct_system(prior_ppm=...)`) inside the beams'
      support, divided by the share of the fitted plume's emission that passes there. Where the beams
      sample the cross-section this is the beams' flux; the model supplies only the unsampled part's
      shape. It does not carry the tomographic field's low bias (the L1 term and the background trade
      mass for background) nor the inversion's all-or-nothing rate.

    The headline (`method`): `inversion` (`cfg.headline`, the default), or with `auto`
    `model_mass_balance` when the beams' support holds at least `cfg.combine_min_share` of the fitted
    plume's flux in its cross-sections, else `inversion`.
    Returns {"emission_g_s", "ci95_g_s", "method", "inversion", "mass_balance", "model_mass_balance",
    "model_ppm", "model_reconstruction"}."""
    from lfscan_cli.gas.reconstruct import ReconstructConfig, debiased, reconstruct_system

    cfg = cfg or FluxConfig()
    rconfig = rconfig or ReconstructConfig()
    if rec is None:
        rec = reconstruct_system(system, world, rconfig)
    inv = invert_source(
        system,
        world,
        gas,
        wind,
        stability=stability,
        cfg=cfg,
        **record_wander(wind_record, system, wind, cfg),
    )
    model = model_field(inv, world, gas, wind)
    q_inv = inv["emission_g_s"]
    # The tomographic field's mass without the L1 term's shrinkage (its active set and background kept).
    mb = mass_balance(
        debiased(rec, world, rconfig),
        world,
        wind,
        gas.ppm_per_g_m3,
        cfg,
        model_ppm=model,
        model_rate_g_s=q_inv,
    )
    rec_m = reconstruct_system(system, world, rconfig, prior_ppm=model, check_plume=False)
    mbm = mass_balance(rec_m, world, wind, gas.ppm_per_g_m3, cfg, model_ppm=model, model_rate_g_s=q_inv)
    mbm["method"] = "model_mass_balance"
    share = mbm["sampled_flux_share"]
    use_mb = (
        cfg.headline == "auto"
        and q_inv > 0
        and math.isfinite(mbm["emission_g_s"])
        and share is not None
        and share >= cfg.combine_min_share
    )
    head = mbm if use_mb else inv
    boot = inv["ci95_g_s"]
    inv = dict(inv, ci95_bootstrap_g_s=boot, ci95_g_s=_calibrated_ci(boot, q_inv, q_inv, cfg.model_error_rel))
    mbm["ci95_g_s"] = _calibrated_ci(boot, q_inv, mbm["emission_g_s"], cfg.model_error_rel)
    ci = inv["ci95_g_s"] if head is not mbm else mbm["ci95_g_s"]
    ci_method = (
        f"{inv['ci_method']}, widened by a model error of {cfg.model_error_rel:g} (log std, added in "
        "quadrature on each side; the default 0.25 is the smallest whose intervals held the truth in >= 95 % of "
        "the crossed dev campaigns, cases 1000+ of benchmarks/gas_targets.py: 133 of 138, plume-survey and "
        "plume2; `--table-from benchmarks/gas_calibration_dev_rows6.jsonl --calibrate`)"
    )
    return {
        "emission_g_s": head["emission_g_s"],
        "ci95_g_s": ci,
        "ci_method": ci_method,
        "method": head["method"],
        "inversion": inv,
        "mass_balance": mb,
        "model_mass_balance": mbm,
        "model_ppm": model,
        "model_reconstruction": rec_m,
    }


def record_wander(wind_record, system: BeamSystem, wind: WindConfig, cfg: FluxConfig) -> dict:
    """`invert_source`'s wander arguments from a station's record ({} without one): the smoothed
    wander at each beam's time and at the 24 times over the beams' span `model_field` averages."""
    if wind_record is None:
        return {}
    if system.t_s is None or not len(system.t_s):
        raise GasError("a wind record needs the beams' times")
    wind_record.check_spans(system.t_s)
    t = system.t_s
    ts = np.linspace(float(t.min()), float(t.max()), 24)
    return {
        "wander_deg": wind_record.wander_deg(t, wind.from_deg, cfg.record_smooth_s),
        "wander_series_deg": [
            float(v) for v in wind_record.wander_deg(ts, wind.from_deg, cfg.record_smooth_s)
        ],
    }


def _calibrated_ci(ci: list, q_ref: float, q: float, model_error: float) -> list:
    """The bootstrap interval of the rate `q_ref` (its relative spread, each side in log space) carried
    to the estimate `q` and widened by the model error in quadrature: q exp(-+sqrt(w^2 + (1.96 s)^2))."""
    if ci[0] is None or not (q_ref > 0 and math.isfinite(q) and q > 0):
        return [None, None]
    z = 1.959964 * model_error
    w_hi = math.hypot(math.log(max(ci[1], q_ref) / q_ref), z)
    lo = 0.0 if ci[0] <= 0 else q * math.exp(-math.hypot(math.log(q_ref / min(ci[0], q_ref)), z))
    return [float(lo), float(q * math.exp(w_hi))]
