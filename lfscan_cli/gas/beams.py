"""Beams: the path integral of the plume along the leader-follower segment, and the sensor model.

A beam's value is the whole path integral in ppm*m: background_ppm * length + the integral of the
excess along the segment. The excess integral is computed by vectorised adaptive Gauss-Kronrod
(7/15 points, interval bisection) until each beam's error estimate |K15 - G7| summed over its
intervals is at most max(abs_tol_ppm_m, rel_tol * |integral|) (defaults 1e-4 ppm*m and 1e-6: far
below any sensor's noise). `beam_integral_slow` does the same with scipy.integrate.quad, one beam at
a time, as the reference.

Points are local metres (north_m, east_m, up_m) from the world origin; `t_s` is the beam's time
(seconds on the plume's clock, UNIX in flights) for the unsteady plume, or None.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.gas.config import SensorConfig
from lfscan_cli.gas.plume import Plume
from lfscan_cli.gas.raytrace import line_of_sight_clear

# QUADPACK qk15 nodes (Kronrod, on [0, 1] of the half interval) and weights; Gauss 7 on every other node.
_XK = np.array(
    [
        0.991455371120812639206854697526329,
        0.949107912342758524526189684047851,
        0.864864423359769072789712788640926,
        0.741531185599394439863864773280788,
        0.586087235467691130294144845693013,
        0.405845151377397166906606412076961,
        0.207784955007898467600689403773245,
        0.0,
    ]
)
_WK = np.array(
    [
        0.022935322010529224963732008058970,
        0.063092092629978553290700663189204,
        0.104790010322250183839876322541518,
        0.140653259715525918745189590510238,
        0.169004726639267902826583426598550,
        0.190350578064785409913256402421014,
        0.204432940075298892414161999234649,
        0.209482141084727828012999174891714,
    ]
)
_WG = np.array(
    [
        0.129484966168869693270611432679082,
        0.279705391489276667901467771423780,
        0.381830050505118944950369775488975,
        0.417959183673469387755102040816327,
    ]
)
_NODES = np.concatenate([-_XK[:-1], _XK[::-1]])  # 15 nodes in [-1, 1]
_WK15 = np.concatenate([_WK[:-1], _WK[::-1]])
_WG15 = np.zeros(15)
_WG15[[1, 3, 5]] = _WG[:3]
_WG15[[13, 11, 9]] = _WG[:3]
_WG15[7] = _WG[3]

ABS_TOL_PPM_M = 1e-4
REL_TOL = 1e-6


def beam_excess_ppm_m(
    plume: Plume,
    a_m: np.ndarray,
    b_m: np.ndarray,
    t_s: np.ndarray | None = None,
    *,
    abs_tol_ppm_m: float = ABS_TOL_PPM_M,
    rel_tol: float = REL_TOL,
    initial_pieces: int = 4,
    max_rounds: int = 40,
    ground_up_m: np.ndarray | None = None,
    excess_fn=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Integral of the excess (ppm) along M segments a -> b (local metres), ppm*m, and its error estimate.

    `ground_up_m` (M, S): per beam, each source's ground (see `Plume.excess_g_m3`).
    `excess_fn(beam (K,), north_m, east_m, up_m (K, 15))` -> ppm (K, 15) replaces `plume` (a plume per
    beam: the env's per-episode plumes, `gas/envplume.py`).
    Returns (value (M,), error_estimate (M,)).
    """
    a = np.asarray(a_m, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b_m, dtype=np.float64).reshape(-1, 3)
    m = a.shape[0]
    t_all = None if t_s is None else np.broadcast_to(np.asarray(t_s, dtype=np.float64), (m,))
    value = np.zeros(m)
    error = np.zeros(m)
    if m == 0:
        return value, error
    # Active intervals: beam id, s0, s1 in [0, 1] of the segment.
    k = initial_pieces
    beam = np.repeat(np.arange(m), k)
    s0 = np.tile(np.arange(k) / k, m)
    s1 = s0 + 1.0 / k
    length = np.linalg.norm(b - a, axis=1)
    tol = None
    for rnd in range(max_rounds):
        half = 0.5 * (s1 - s0)
        mid = 0.5 * (s1 + s0)
        s = mid[:, None] + half[:, None] * _NODES[None, :]
        p = a[beam][:, None, :] + s[:, :, None] * (b - a)[beam][:, None, :]
        t = None if t_all is None else np.broadcast_to(t_all[beam][:, None], s.shape)
        g = None if ground_up_m is None else ground_up_m[beam][:, None, :]
        if excess_fn is None:
            f = plume.excess_ppm(p[..., 0], p[..., 1], p[..., 2], t, g)
        else:
            f = excess_fn(beam, p[..., 0], p[..., 1], p[..., 2])
        scale = half * length[beam]
        kv = (f @ _WK15) * scale
        gv = (f @ _WG15) * scale
        err = np.abs(kv - gv)
        if tol is None:
            est = np.bincount(beam, weights=kv, minlength=m)
            tol = np.maximum(abs_tol_ppm_m, rel_tol * np.abs(est))
        # An interval is done when its error is within its share of the beam's tolerance; in the last
        # round everything left is taken as it is (its error estimate says how good that is).
        done = err <= (s1 - s0) * tol[beam] if rnd < max_rounds - 1 else np.ones(len(beam), bool)
        value += np.bincount(beam[done], weights=kv[done], minlength=m)
        error += np.bincount(beam[done], weights=err[done], minlength=m)
        if done.all():
            break
        keep = ~done
        beam, s0, s1, mid = beam[keep], s0[keep], s1[keep], mid[keep]
        beam = np.repeat(beam, 2)
        s0, s1 = np.stack([s0, mid], 1).ravel(), np.stack([mid, s1], 1).ravel()
    return value, error


def beam_integral_slow(
    plume: Plume, a_m, b_m, t_s=None, *, epsabs: float = 1e-9, epsrel: float = 1e-10
) -> float:
    """One beam's excess integral (ppm*m) by scipy.integrate.quad on the same integrand: the reference."""
    from scipy.integrate import quad

    a = np.asarray(a_m, dtype=np.float64)
    b = np.asarray(b_m, dtype=np.float64)
    d = b - a
    length = float(np.linalg.norm(d))

    def f(s: float) -> float:
        p = a + s * d
        return float(plume.excess_ppm(p[0], p[1], p[2], t_s))

    val, _ = quad(f, 0.0, 1.0, epsabs=epsabs, epsrel=epsrel, limit=500, points=np.linspace(0, 1, 9)[1:-1])
    return val * length


class BeamSimulator:
    """Simulated open-path laser between the two UAVs: clear line of sight, exact integral, sensor noise.

    `measure(t_s, leader_m, follower_m)` takes (M,) times and (M, 3) local metres (north, east, up) and
    returns (ppm_m (M,), valid (M,) bool): invalid beams (blocked line of sight, beyond range) are
    NaN. Noise: N(0, noise_ppm_m^2 + (noise_rel * true)^2); readings below the detection floor are 0.
    """

    def __init__(
        self,
        plume: Plume,
        world=None,
        sensor: SensorConfig | None = None,
        *,
        seed: int | None = None,
        noise_stream: int = 0,
    ):
        self.plume = plume
        self.world = world
        self.sensor = sensor or plume.config.sensor
        # One noise sequence per (seed, stream): a campaign's sorties pass their number as the stream, so
        # sortie k's i-th reading does not repeat sortie 1's i-th noise draw. Stream 0 is the single run.
        key = [plume.config.seed if seed is None else seed, 0xBEA] + ([noise_stream] if noise_stream else [])
        self.rng = np.random.default_rng(key)

    def true_ppm_m(self, t_s, leader_m, follower_m) -> np.ndarray:
        """The noiseless path integral including background, ppm*m (no line-of-sight test)."""
        a = np.asarray(leader_m, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(follower_m, dtype=np.float64).reshape(-1, 3)
        ex, _ = beam_excess_ppm_m(self.plume, a, b, t_s)
        return ex + self.plume.config.background_ppm * np.linalg.norm(b - a, axis=1)

    def clear(self, leader_m, follower_m) -> np.ndarray:
        """(M,) bool: line of sight clear through the world (always True without a world) and in range."""
        a = np.asarray(leader_m, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(follower_m, dtype=np.float64).reshape(-1, 3)
        ok = np.linalg.norm(b - a, axis=1) <= self.sensor.max_range_m
        if self.world is not None and len(a):
            ok &= line_of_sight_clear(self.world.occupied, self.world.voxel_m, a, b)
        return ok

    def measure(self, t_s, leader_m, follower_m) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray(leader_m, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(follower_m, dtype=np.float64).reshape(-1, 3)
        t = None if t_s is None else np.broadcast_to(np.asarray(t_s, dtype=np.float64), (len(a),))
        ok = self.clear(a, b)
        out = np.full(len(a), np.nan)
        if ok.any():
            true = self.true_ppm_m(None if t is None else t[ok], a[ok], b[ok])
            s = self.sensor
            sd = np.sqrt(s.noise_ppm_m**2 + (s.noise_rel * true) ** 2)
            meas = np.maximum(true + sd * self.rng.standard_normal(len(true)), 0.0)
            meas[meas < s.floor_ppm_m] = 0.0
            out[ok] = meas
        return out, ok
