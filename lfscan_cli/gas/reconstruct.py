"""3D excess-concentration field from beams: a regularised, non-negative inverse problem on scipy.sparse.

Model: beam i measures y_i = b * L_i + sum_j A_ij x_j + noise, with L_i its length (m), A_ij the
length (m) of beam i inside voxel j (exact segment-voxel intersection, `raytrace.segment_voxels`),
x_j >= 0 the mean excess (ppm) in voxel j and b >= 0 the background (ppm), estimated with the field.
The unknowns are the free voxels that at least one used beam crosses (`observed`) and their free
neighbours (`support`, one voxel around by default, so the smoothness bridges the gaps between
beams); elsewhere the field is unknown and stored as 0. Solved:

    minimise 1/2 |A x + L b - y|^2 + 1/2 lam_s |D x|^2 + 1/2 lam_d |x|^2 + lam_1 sum(x),   x >= 0, b >= 0

D the differences between face-neighbouring unknown voxels (smoothness), lam_s = smooth * s and
lam_d = damping * s with s the mean of diag(A^T A) (relative to how strongly a typical voxel is
measured, so they do not depend on the voxel size or the beam count), and lam_1 = sparsity_sigma *
noise * sqrt(s) (the L1 term, linear because x >= 0, keeps voxels that only the noise would lift at 0:
without it the non-negative field soaks up positive noise and the background comes out low), by
L-BFGS-B with bounds and the exact gradient (sparse products only).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import scipy.sparse as sp

from lfscan_cli.config import check, setting
from lfscan_cli.errors import GasError
from lfscan_cli.gas.beamsfile import Beams
from lfscan_cli.gas.raytrace import segment_voxels


@dataclass
class ReconstructConfig:
    """Regularisation and solver settings of the reconstruction."""

    TABLE: ClassVar[str] = "reconstruct"

    smooth: float = setting(0.3, ge=0.0, le=1e3)
    """Smoothness weight relative to the mean data weight of a voxel (0 = none)."""
    damping: float = setting(1e-3, ge=0.0, le=1e3)
    """Ridge weight on the field relative to the mean data weight of a voxel."""
    sparsity_sigma: float = setting(1.5, ge=0.0, le=100.0)
    """L1 weight in noise units: a voxel stays 0 unless the beams through it see it at this many sigma."""
    noise_ppm_m: float | None = setting(None, gt=0.0, le=1e4)
    """Beam noise for the L1 weight, ppm*m; None = estimated from the beams nearest the background."""
    support_vox: int = setting(1, ge=0, le=5)
    """Unknowns: the voxels beams cross grown by this many free neighbours (smoothness bridges gaps)."""
    background_tol_sigma: float = setting(0.5, ge=0.0, le=1e3)
    """The solve keeps the background within this many beam-noise sigmas (per metre of the median beam)
    of the background beams' estimate (`background_estimate`): the L1 term would otherwise lift it
    where most beams are in the plume (a uniform lift costs nothing, voxels do)."""
    prior_damping: float = setting(10.0, ge=0.0, le=1e3)
    """Model-based option: ridge weight on the correction to the prior, relative as `damping`."""
    max_iter: int = setting(3000, ge=1, le=1_000_000)
    """L-BFGS-B iteration limit."""
    rel_tol: float = setting(1e-10, ge=0.0, le=1.0)
    """L-BFGS-B stops when the relative objective decrease is below this."""

    def __post_init__(self) -> None:
        check(self)


@dataclass
class BeamSystem:
    """The linear system of usable beams in a world."""

    A: sp.csr_matrix
    """(M, n) metres of beam i in unknown voxel j."""
    length_m: np.ndarray
    """(M,) beam lengths, metres."""
    y_ppm_m: np.ndarray
    """(M,) beam readings, ppm*m."""
    voxels: np.ndarray
    """(n,) sorted flat indices (C order into the world shape) of the unknown voxels (the support)."""
    observed: np.ndarray
    """Sorted flat indices of the voxels some used beam crosses (a subset of `voxels`)."""
    used: np.ndarray
    """(M_all,) bool: which beams of the input are in the system."""
    leader_m: np.ndarray
    """(M, 3) local metres (north, east, up) of the used beams' leader ends."""
    follower_m: np.ndarray
    beams_outside: int
    beams_blocked: int
    t_s: np.ndarray | None = None
    """(M,) the used beams' times (UNIX seconds) when known: the bootstrap's passes."""


def build_system(beams: Beams, world, *, dilate_vox: int = 1) -> BeamSystem:
    """Beams -> sparse system on the world's free voxels. Beams leaving the grid or crossing an occupied
    voxel are dropped and counted; none left, or none through the plume, is a GasError."""
    if len(beams) == 0:
        raise GasError("no beams to use")
    a, b = beams.local_m(world)
    return build_system_local(a, b, beams.ppm_m, world, dilate_vox=dilate_vox, t_s=beams.t_unix_s)


def build_system_local(
    a: np.ndarray, b: np.ndarray, y: np.ndarray, world, *, dilate_vox: int = 1, t_s: np.ndarray | None = None
) -> BeamSystem:
    """`build_system` for beams already in local metres (north, east, up).

    The unknowns are the crossed voxels grown by `dilate_vox` free face neighbours (the smoothness
    fills the gaps between beams there, which a cross-section's flux needs)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    # The world is a box, so a segment lies in it exactly when both ends do: a beam with an end
    # outside is refused before ray tracing (tracing a beam thousands of km long, e.g. one bad
    # latitude, would cost memory in proportion to its length).
    extent_m = np.asarray(world.shape, dtype=np.float64) * world.voxel_m
    ends_in = np.all((a >= 0) & (a <= extent_m) & (b >= 0) & (b <= extent_m), axis=1)
    flat = np.full((len(a), 1), -1, dtype=np.int64)
    seg = np.zeros((len(a), 1))
    if ends_in.any():
        f_in, s_in = segment_voxels(a[ends_in], b[ends_in], world.shape, world.voxel_m)
        flat = np.full((len(a), f_in.shape[1]), -1, dtype=np.int64)
        seg = np.zeros((len(a), f_in.shape[1]))
        flat[ends_in], seg[ends_in] = f_in, s_in
    real = seg > 0
    outside = ~ends_in | (real & (flat < 0)).any(axis=1)
    occ = world.occupied.reshape(-1)
    blocked = ~outside & ((flat >= 0) & occ[np.maximum(flat, 0)]).any(axis=1)
    # Only beams inside the world have a length worth computing (1e308 m squared overflows).
    length = np.linalg.norm(np.where(ends_in[:, None], b - a, 0.0), axis=1)
    used = ~outside & ~blocked & (length > 0)
    if not used.any():
        if outside.all():
            raise GasError(
                f"all {len(a)} beams lie (partly) outside the world "
                f"({world.shape[0]} x {world.shape[1]} x {world.shape[2]} voxels of {world.voxel_m:g} m): wrong --world?"
            )
        raise GasError(
            f"no usable beam: {int(outside.sum())} leave the world, {int(blocked.sum())} cross terrain or obstacles"
        )
    rows = np.nonzero(used)[0]
    f = flat[rows]
    s = seg[rows]
    keep = f >= 0
    r_idx = np.broadcast_to(np.arange(len(rows))[:, None], f.shape)[keep]
    observed = np.unique(f[keep])
    voxels = observed
    if dilate_vox > 0:
        from scipy.ndimage import binary_dilation

        m = np.zeros(world.occupied.size, dtype=bool)
        m[observed] = True
        m = binary_dilation(m.reshape(world.shape), iterations=dilate_vox) & ~world.occupied
        voxels = np.flatnonzero(m)
    col = np.searchsorted(voxels, f[keep])
    A = sp.csr_matrix((s[keep], (r_idx, col)), shape=(len(rows), len(voxels)))
    A.sum_duplicates()
    return BeamSystem(
        observed=observed,
        A=A,
        length_m=length[rows],
        y_ppm_m=np.asarray(y, dtype=np.float64)[rows],
        voxels=voxels,
        used=used,
        leader_m=a[rows],
        follower_m=b[rows],
        beams_outside=int(outside.sum()),
        beams_blocked=int(blocked.sum()),
        t_s=None if t_s is None else np.asarray(t_s, dtype=np.float64)[rows],
    )


def neighbour_differences(voxels: np.ndarray, shape: tuple[int, int, int]) -> sp.csr_matrix:
    """(P, n) sparse: +1/-1 rows for every pair of face-neighbouring voxels among `voxels` (flat, sorted)."""
    n = len(voxels)
    pos = np.full(int(np.prod(shape)), -1, dtype=np.int64)
    pos[voxels] = np.arange(n)
    ijk = np.stack(np.unravel_index(voxels, shape), axis=1)
    rows_i, rows_j = [], []
    for ax in range(3):
        nb = ijk.copy()
        nb[:, ax] += 1
        ok = nb[:, ax] < shape[ax]
        j = np.full(n, -1, dtype=np.int64)
        j[ok] = pos[np.ravel_multi_index(tuple(nb[ok].T), shape)]
        good = j >= 0
        rows_i.append(np.nonzero(good)[0])
        rows_j.append(j[good])
    i = np.concatenate(rows_i)
    j = np.concatenate(rows_j)
    p = len(i)
    data = np.concatenate([np.ones(p), -np.ones(p)])
    r = np.concatenate([np.arange(p), np.arange(p)])
    c = np.concatenate([i, j])
    return sp.csr_matrix((data, (r, c)), shape=(p, n))


def background_estimate(y: np.ndarray, length_m: np.ndarray) -> tuple[float, float]:
    """(background ppm, beam noise ppm*m) from the lowest path-averaged readings.

    Beams that miss the plume read background * length + noise; the plume only adds, so those beams
    form the lowest cluster of path averages y / L. Not the median of all beams: a policy that seeks
    the plume can keep most of its beams in it (a learned policy's campaign had the median at 8.1
    ppm over a 1.9 ppm background, and then every beam looked like background). From the 1st
    percentile of y / L upwards, repeated to convergence: the noise sigma is the rms of the readings
    below the background (beams of the cluster only; for a normal distribution their mean square is
    sigma^2) and the background the median path average of the beams reading at most 2.5 sigma
    above it (the cluster; from below it climbs to the cluster's median, the plume's beams above
    stay out). Needs only a few per cent of the beams to miss the plume; with no plume it is the
    median of all beams (clipped at 2.5 sigma). Readings of 0 or less (below the sensor's detection
    floor, or dropouts: a path through air always reads its background) say nothing about the
    level and are left out.
    """
    y = np.asarray(y, dtype=np.float64)
    L = np.asarray(length_m, dtype=np.float64)
    pos = (y > 0) & (L > 0)
    if pos.sum() < 2:
        return 0.0, 1.0
    y, L = y[pos], L[pos]
    v = y / L
    b = float(np.percentile(v, 1))
    sigma = 1.0
    for _ in range(60):
        e = y - b * L
        neg = e[e <= 0]
        sigma = float(np.sqrt(np.mean(neg * neg))) if neg.size else sigma
        b_new = float(np.median(v[e <= 2.5 * sigma]))
        done = abs(b_new - b) * float(np.median(L)) <= 1e-3 * sigma
        b = b_new
        if done:
            break
    e = y - b * L
    neg = e[e <= 0]
    sigma = float(np.sqrt(np.mean(neg * neg))) if neg.size else sigma
    return b, sigma


def noise_estimate_ppm_m(y: np.ndarray, length_m: np.ndarray) -> float:
    """Beam noise, ppm*m: the rms of the readings below the background (`background_estimate`).

    Beams that miss the plume read background * length + noise; those below the background are
    such beams (the plume only adds), and for a normal distribution their mean square is sigma^2.
    """
    return background_estimate(y, length_m)[1]


def regularisation_weights(
    A: sp.csr_matrix, config: ReconstructConfig, noise_ppm_m: float = 1.0
) -> tuple[float, float, float]:
    """(lam_s, lam_d, lam_1): smooth and damping times s = mean diag(A^T A); sparsity_sigma * noise * sqrt(s).

    At x_j = 0 the data gradient of voxel j is the sum of A_ij r_i, of std noise * sqrt(s_j) for noise
    residuals r: an L1 weight of k times that keeps voxels that only noise would lift at 0 (at k sigma).
    """
    colsq = np.asarray(A.multiply(A).sum(axis=0)).ravel()
    s = float(colsq.mean()) if colsq.size else 1.0
    return config.smooth * s, config.damping * s, config.sparsity_sigma * noise_ppm_m * math.sqrt(s)


def no_plume_check(system: BeamSystem, noise_ppm_m: float = 1.0) -> None:
    """GasError when no beam reads clearly above the background: 5 noise sigmas (at least 5
    `noise_ppm_m`) over the background, both from the background beams (`background_estimate`; not
    the spread of all beams, which a plume in most of them makes as wide as the plume itself)."""
    y, L = system.y_ppm_m, system.length_m
    bg, sigma = background_estimate(y, L)
    ex = y - bg * L
    thr = 5.0 * max(sigma, noise_ppm_m)
    if not (ex > thr).any():
        raise GasError(
            f"no beam passes through the plume: all {len(y)} beams are within {thr:.2g} ppm*m of the "
            f"background ({bg:.3g} ppm)"
        )


@dataclass
class Reconstruction:
    """A reconstructed field on a world's voxels."""

    excess_ppm: np.ndarray
    """(X, Y, Z) mean excess per voxel, ppm (0 where not observed)."""
    observed: np.ndarray
    """(X, Y, Z) bool: voxels crossed by at least one used beam."""
    support: np.ndarray
    """(X, Y, Z) bool: the unknowns (observed voxels and their free neighbours)."""
    background_ppm: float
    beams_used: int
    beams_outside: int
    beams_blocked: int
    residual_rms_ppm_m: float
    iterations: int
    solve_s: float
    system: BeamSystem = field(repr=False)


def solve_system(
    system: BeamSystem, config: ReconstructConfig, shape, prior: np.ndarray | None = None
) -> tuple[np.ndarray, float, int]:
    """(x (n,), background_ppm, iterations) minimising the regularised objective with x, b >= 0.

    `prior` (n,) ppm, the model-based option: x = prior + d, the smoothness and the ridge act on the
    correction d (no L1 term: the prior already says where the plume is not), x >= 0 still."""
    from scipy.optimize import minimize

    A = system.A
    At = A.T.tocsr()
    L = system.length_m
    y = system.y_ppm_m
    n = A.shape[1]
    D = neighbour_differences(system.voxels, shape)
    DtD = (D.T @ D).tocsr()
    bg_est, noise_est = background_estimate(y, L)
    noise = config.noise_ppm_m or noise_est
    lam_s, lam_d, lam_1 = regularisation_weights(A, config, noise)
    x_p = np.zeros(n) if prior is None else np.asarray(prior, dtype=np.float64)
    if prior is not None:
        # The correction is held to the prior unless the beams insist: without that pull it trades
        # with the background (a constant lift of the support looks like more background).
        lam_1 = 0.0
        lam_d = regularisation_weights(A, dataclasses.replace(config, damping=config.prior_damping))[1]
    y_eff = y - A @ x_p  # the data the correction explains
    # Start: the background of the beams that miss the plume, field 0.
    b0 = bg_est
    z0 = np.zeros(n + 1)
    z0[-1] = max(b0, 0.0)
    tol = config.background_tol_sigma * noise_est / float(np.median(L))
    b_lo, b_hi = max(b0 - tol, 0.0), max(b0 + tol, 0.0)
    scale = float(np.dot(y, y)) or 1.0
    y = y_eff

    def fg(z: np.ndarray) -> tuple[float, np.ndarray]:
        x = z[:-1]
        r = A @ x + L * z[-1] - y
        dx = DtD @ x
        f = 0.5 * (r @ r) + 0.5 * lam_s * (x @ dx) + 0.5 * lam_d * (x @ x) + lam_1 * x.sum()
        g = np.empty_like(z)
        g[:-1] = At @ r + lam_s * dx + lam_d * x + lam_1
        g[-1] = L @ r
        return f / scale, g / scale

    from threadpoolctl import threadpool_limits

    # L-BFGS-B does thousands of BLAS calls on vectors of ~1e4: threads only add their wake-up cost
    # (measured: 20x slower with OpenBLAS's threads than with one on this 2-core machine).
    with threadpool_limits(limits=1, user_api="blas"):
        res = minimize(
            fg,
            z0,
            jac=True,
            method="L-BFGS-B",
            bounds=[(-float(v), None) for v in x_p] + [(b_lo, b_hi)],
            options={"maxiter": config.max_iter, "ftol": config.rel_tol, "gtol": 1e-12, "maxcor": 20},
        )
    return x_p + res.x[:-1], float(res.x[-1]), int(res.nit)


def reconstruct(
    beams: Beams, world, config: ReconstructConfig | None = None, *, check_plume: bool = True
) -> Reconstruction:
    """The excess field of `beams` on `world` (see the module docstring)."""
    return reconstruct_system(build_system(beams, world), world, config, check_plume=check_plume)


def reconstruct_system(
    system: BeamSystem,
    world,
    config: ReconstructConfig | None = None,
    *,
    check_plume: bool = True,
    prior_ppm: np.ndarray | None = None,
) -> Reconstruction:
    """The field from a built system. `prior_ppm` (X, Y, Z): the model-based option (a fitted plume,
    `flux.model_field`): the beams correct the prior where they reach, the prior stands elsewhere."""
    import time

    config = config or ReconstructConfig()
    if check_plume:
        no_plume_check(system)
    t0 = time.perf_counter()
    pv = None if prior_ppm is None else np.asarray(prior_ppm, dtype=np.float64).reshape(-1)[system.voxels]
    x, bg, nit = solve_system(system, config, world.shape, prior=pv)
    dt = time.perf_counter() - t0
    r = system.A @ x + system.length_m * bg - system.y_ppm_m
    field_ = np.zeros(int(np.prod(world.shape)))
    if prior_ppm is not None:
        field_[:] = np.asarray(prior_ppm, dtype=np.float64).reshape(-1)
    field_[system.voxels] = x
    obs = np.zeros(field_.shape, dtype=bool)
    obs[system.observed] = True
    sup = np.zeros(field_.shape, dtype=bool)
    sup[system.voxels] = True
    return Reconstruction(
        excess_ppm=field_.reshape(world.shape),
        observed=obs.reshape(world.shape),
        support=sup.reshape(world.shape),
        background_ppm=bg,
        beams_used=int(system.A.shape[0]),
        beams_outside=system.beams_outside,
        beams_blocked=system.beams_blocked,
        residual_rms_ppm_m=float(np.sqrt(np.mean(r * r))),
        iterations=nit,
        solve_s=dt,
        system=system,
    )


def debiased(rec: Reconstruction, world, config: ReconstructConfig | None = None) -> Reconstruction:
    """The field refitted without the L1 term on its active set (the voxels the L1 solution left > 0),
    the background held at the L1 solution's: the L1 term shrinks every active voxel (a low bias of
    the mass, measured 0.76 of the truth's on dev campaigns, 0.94 after), the active set and the
    background it chose are kept (the L1 term's job: noise stays out, the background stays honest).
    Smoothness and ridge as in the solve. For the mass balance; the reconstruction itself is unchanged."""
    from scipy.optimize import minimize
    from threadpoolctl import threadpool_limits

    config = config or ReconstructConfig()
    system = rec.system
    A = system.A
    At = A.T.tocsr()
    y = system.y_ppm_m - rec.background_ppm * system.length_m
    DtD = (lambda D: (D.T @ D).tocsr())(neighbour_differences(system.voxels, world.shape))
    lam_s, lam_d, _ = regularisation_weights(A, config)
    x0 = rec.excess_ppm.reshape(-1)[system.voxels]
    scale = float(y @ y) or 1.0

    def fg(x: np.ndarray) -> tuple[float, np.ndarray]:
        r = A @ x - y
        dx = DtD @ x
        f = 0.5 * (r @ r) + 0.5 * lam_s * (x @ dx) + 0.5 * lam_d * (x @ x)
        return f / scale, (At @ r + lam_s * dx + lam_d * x) / scale

    with threadpool_limits(limits=1, user_api="blas"):
        res = minimize(
            fg,
            x0,
            jac=True,
            method="L-BFGS-B",
            bounds=[(0.0, None) if v > 0 else (0.0, 0.0) for v in x0],
            options={"maxiter": config.max_iter, "ftol": config.rel_tol, "gtol": 1e-12, "maxcor": 20},
        )
    field_ = rec.excess_ppm.reshape(-1).copy()
    field_[system.voxels] = res.x
    r = A @ res.x + system.length_m * rec.background_ppm - system.y_ppm_m
    return dataclasses.replace(
        rec, excess_ppm=field_.reshape(world.shape), residual_rms_ppm_m=float(np.sqrt(np.mean(r * r)))
    )


def peak(rec: Reconstruction, world) -> tuple[float, tuple[float, float, float]]:
    """(peak_ppm, (lat_deg, lon_deg, alt_m AMSL) of the peak voxel's centre)."""
    i = int(np.argmax(rec.excess_ppm))
    idx = np.array(np.unravel_index(i, world.shape))
    lat, lon, alt = world.voxel_to_lla(idx)
    return float(rec.excess_ppm.reshape(-1)[i]), (float(lat), float(lon), float(alt))


def truth_metrics(
    rec: Reconstruction, true_excess_ppm: np.ndarray, voxel_m: float, ppm_per_g_m3: float
) -> dict:
    """rmse_ppm, correlation (over observed voxels), mass_recovery, and the same over all free voxels."""
    obs = rec.observed
    est = rec.excess_ppm[obs]
    tru = true_excess_ppm[obs]
    v = voxel_m**3
    out = {
        "rmse_ppm": float(np.sqrt(np.mean((est - tru) ** 2))),
        "correlation": _corr(est, tru),
        "mass_recovery": float(est.sum() / tru.sum()) if tru.sum() > 0 else float("nan"),
        "observed_voxels": int(obs.sum()),
        "true_mass_observed_g": float(tru.sum() * v / ppm_per_g_m3),
        "estimated_mass_g": float(est.sum() * v / ppm_per_g_m3),
    }
    return out


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if a.size < 2 or np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


# --- field files ------------------------------------------------------------------------------------


def save_field(path: str | Path, rec: Reconstruction, world, *, extra: dict | None = None) -> Path:
    """field.npz: excess_ppm, observed, background_ppm, world (occupied, voxel_m, origin_lla), used beams."""
    import io

    from lfscan_cli.atomic import atomic_write_bytes

    arrays = dict(
        excess_ppm=rec.excess_ppm.astype(np.float32),
        observed=rec.observed,
        support=rec.support,
        background_ppm=np.float64(rec.background_ppm),
        occupied=world.occupied,
        voxel_m=np.float64(world.voxel_m),
        origin_lla=np.asarray(world.origin_lla, dtype=np.float64),
        beams_leader_m=rec.system.leader_m.astype(np.float32),
        beams_follower_m=rec.system.follower_m.astype(np.float32),
        beams_ppm_m=rec.system.y_ppm_m.astype(np.float32),
    )
    for k, v in (extra or {}).items():
        arrays[k] = np.asarray(v)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    try:
        return atomic_write_bytes(path, buf.getvalue())
    except OSError as e:
        raise GasError(f"cannot write field file {path}: {e.strerror or e}") from None


def load_field(path: str | Path) -> dict[str, np.ndarray]:
    """A field.npz as a dict of arrays; anything else is a GasError."""
    import zipfile

    p = Path(path)
    if not p.is_file():
        raise GasError(f"no such field file: {p}")
    if not zipfile.is_zipfile(p):
        raise GasError(f"{p} is not a field file (.npz written by lfscan gas reconstruct)")
    try:
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise GasError(f"{p} is not a readable field file: {e}") from None
    for k in ("excess_ppm", "observed", "occupied", "voxel_m", "origin_lla"):
        if k not in d:
            raise GasError(
                f"{p} is not a field file: it lacks {k} (write one with lfscan gas reconstruct -o)"
            )
    return d
