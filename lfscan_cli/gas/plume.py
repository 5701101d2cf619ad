"""Steady Gaussian plume with ground reflection, Briggs dispersion and seeded meandering / puffs.

For a point source of rate Q (g/s) at height H above flat ground, carried by a wind of speed u:

    C(x, y, z) = Q / (2 pi u sy sz) exp(-y^2 / 2 sy^2) [exp(-(z - H)^2 / 2 sz^2) + exp(-(z + H)^2 / 2 sz^2)]

x downwind, y crosswind (metres from the source), z height above the source's ground; C = 0 upwind
(x <= 0) and below the ground (z < 0). sy(x), sz(x) are Briggs' (1973) fits to the Pasquill-Gifford
curves, open country or urban, with the initial spread `source_sigma_m` added in quadrature. Ground
reflection makes the crosswind-integrated flux u * integral of C over y and z >= 0 equal Q at every x.

Frames: points are local metres from the world origin, `north_m`, `east_m`, `up_m` (up from the
origin altitude). A source's ground is the world's terrain top at its column (flat-ground plume from
there on: the model does not follow the hills). Concentrations: g/m3, or ppm at the config's
temperature and pressure (excess over background unless a name says `total`).

Unsteadiness, seeded by `GasConfig.seed` and evaluable at any time without state: the wind direction
wanders by delta(t) (a stationary process with exponential autocorrelation, std `meander_deg`, time
scale `meander_tau_s`, random Fourier features), and a lognormal puff factor of mean 1 rides with the
air along the plume axis, f(x - u t) (std `puff_rel`, correlation length `puff_length_m`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfscan_cli.gas.config import GasConfig

# Briggs (1973) sigma_y, sigma_z as a * x * (1 + b x)^c, per terrain and class (Griffiths 1994 table).
_BRIGGS: dict[str, dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]] = {
    "rural": {
        "A": ((0.22, 0.0001, -0.5), (0.20, 0.0, 1.0)),
        "B": ((0.16, 0.0001, -0.5), (0.12, 0.0, 1.0)),
        "C": ((0.11, 0.0001, -0.5), (0.08, 0.0002, -0.5)),
        "D": ((0.08, 0.0001, -0.5), (0.06, 0.0015, -0.5)),
        "E": ((0.06, 0.0001, -0.5), (0.03, 0.0003, -1.0)),
        "F": ((0.04, 0.0001, -0.5), (0.016, 0.0003, -1.0)),
    },
    "urban": {
        "A": ((0.32, 0.0004, -0.5), (0.24, 0.001, 0.5)),
        "B": ((0.32, 0.0004, -0.5), (0.24, 0.001, 0.5)),
        "C": ((0.22, 0.0004, -0.5), (0.20, 0.0, 1.0)),
        "D": ((0.16, 0.0004, -0.5), (0.14, 0.0003, -0.5)),
        "E": ((0.11, 0.0004, -0.5), (0.08, 0.0015, -0.5)),
        "F": ((0.11, 0.0004, -0.5), (0.08, 0.0015, -0.5)),
    },
}

_N_FEATURES = 64


def briggs_sigmas(x_m, stability: str, terrain: str = "rural") -> tuple[np.ndarray, np.ndarray]:
    """(sigma_y_m, sigma_z_m) at downwind distance(s) x_m > 0 (Briggs 1973 fits, no initial spread)."""
    (ay, by, cy), (az, bz, cz) = _BRIGGS[terrain][stability]
    x = np.asarray(x_m, dtype=np.float64)
    return ay * x * (1.0 + by * x) ** cy, az * x * (1.0 + bz * x) ** cz


def wind_to_unit(from_deg) -> tuple[np.ndarray, np.ndarray]:
    """(north, east) unit vector the wind blows TOWARDS, for a meteorological FROM direction in degrees."""
    a = np.radians(np.asarray(from_deg, dtype=np.float64))
    return -np.cos(a), -np.sin(a)


@dataclass
class Source:
    """A source placed in a world: position (local metres), ground altitude under it, rate."""

    north_m: float
    east_m: float
    ground_up_m: float
    """Up coordinate of the ground at the source (plume's flat ground), metres above the world origin."""
    height_m: float
    rate_g_s: float

    @property
    def up_m(self) -> float:
        """Up coordinate of the release point, metres above the world origin."""
        return self.ground_up_m + self.height_m


class _Features:
    """A seeded stationary Gaussian process of unit variance via random Fourier features."""

    def __init__(self, rng: np.random.Generator, scale: float, kind: str) -> None:
        if kind == "exp":  # exponential autocorrelation exp(-|d| / scale): Cauchy frequencies
            self.w = rng.standard_cauchy(_N_FEATURES) / scale
        else:  # squared-exponential autocorrelation exp(-d^2 / 2 scale^2): Gaussian frequencies
            self.w = rng.standard_normal(_N_FEATURES) / scale
        self.phi = rng.uniform(0.0, 2.0 * np.pi, _N_FEATURES)

    def __call__(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        if s.size <= 4096:
            return np.cos(np.multiply.outer(s, self.w) + self.phi).sum(axis=-1) * np.sqrt(2.0 / _N_FEATURES)
        out = np.zeros(s.shape)
        for w, p in zip(self.w, self.phi, strict=True):
            out += np.cos(w * s + p)
        return out * np.sqrt(2.0 / _N_FEATURES)


class Plume:
    """The plume of a GasConfig placed in a world (or on flat ground at up = 0 without one).

    `excess_g_m3(north_m, east_m, up_m, t_s=None)` is vectorised over broadcastable arrays; `t_s`
    (UNIX or any seconds) switches the seeded meandering and puffs on; None gives the steady plume.
    """

    def __init__(self, config: GasConfig, world=None) -> None:
        self.config = config
        self.world = world
        self.sources: list[Source] = []
        for s in config.sources:
            ground = 0.0
            if world is not None:
                ground = _ground_up_m(world, s.north_m, s.east_m)
            self.sources.append(Source(s.north_m, s.east_m, ground, s.height_m, s.rate_g_s))
        w = config.wind
        self.transport_speed_mps = [
            float(w.speed_at(max(s.height_m, w.min_transport_height_m))) for s in self.sources
        ]
        t = config.turbulence
        rng = np.random.default_rng([config.seed, 0x6A5])
        self._meander = _Features(rng, t.meander_tau_s, "exp") if t.meander_deg > 0 else None
        self._puffs = (
            [_Features(rng, t.puff_length_m, "se") for _ in self.sources] if t.puff_rel > 0 else None
        )

    @property
    def ppm_per_g_m3(self) -> float:
        return self.config.ppm_per_g_m3

    def direction_from_deg(self, t_s) -> np.ndarray:
        """The wind's FROM direction at time(s) t_s (the mean plus the meander), degrees."""
        base = np.full(np.shape(t_s), self.config.wind.from_deg, dtype=np.float64)
        if self._meander is None or t_s is None:
            return base
        t = np.asarray(t_s, dtype=np.float64)
        # Callers pass one time per beam or per field, repeated over many points: evaluate each once.
        tu, inv = np.unique(t, return_inverse=True)
        return base + self.config.turbulence.meander_deg * self._meander(tu)[inv].reshape(t.shape)

    def excess_g_m3(self, north_m, east_m, up_m, t_s=None, ground_up_m=None) -> np.ndarray:
        """Excess concentration over background at points (and times), g/m3.

        `ground_up_m` (..., S), broadcastable to the points with a last axis per source, replaces each
        source's ground (the env evaluates one plume config over many worlds at once)."""
        cfg = self.config
        arrays = [np.asarray(v, dtype=np.float64) for v in (north_m, east_m, up_m)]
        if t_s is not None:
            arrays.append(np.asarray(t_s, dtype=np.float64))
        arrays = np.broadcast_arrays(*arrays)
        n, e, u = arrays[:3]
        t = arrays[3] if t_s is not None else None
        if t is None or self._meander is None:
            wn, we = wind_to_unit(cfg.wind.from_deg)
        else:
            wn, we = wind_to_unit(self.direction_from_deg(t))
        out = np.zeros(n.shape)
        s0sq = cfg.source_sigma_m**2
        for k, src in enumerate(self.sources):
            dn = n - src.north_m
            de = e - src.east_m
            x = dn * wn + de * we
            y = -dn * we + de * wn
            z = u - (src.ground_up_m if ground_up_m is None else ground_up_m[..., k])
            ok = (x > 0) & (z >= 0)
            if not ok.any():
                continue
            xs = np.where(ok, x, 1.0)
            sy, sz = briggs_sigmas(xs, cfg.wind.stability, cfg.wind.terrain)
            sy2 = sy * sy + s0sq
            sz2 = sz * sz + s0sq
            us = self.transport_speed_mps[k]
            h = src.height_m
            c = (
                src.rate_g_s
                / (2.0 * np.pi * us * np.sqrt(sy2 * sz2))
                * np.exp(-0.5 * y * y / sy2)
                * (np.exp(-0.5 * (z - h) ** 2 / sz2) + np.exp(-0.5 * (z + h) ** 2 / sz2))
            )
            if self._puffs is not None and t is not None:
                sig = cfg.turbulence.puff_rel
                # lognormal with mean 1 and relative std puff_rel
                s2 = np.log1p(sig * sig)
                g = self._puffs[k](xs - us * t)
                c = c * np.exp(np.sqrt(s2) * g - 0.5 * s2)
            out += np.where(ok, c, 0.0)
        return out

    def excess_ppm(self, north_m, east_m, up_m, t_s=None, ground_up_m=None) -> np.ndarray:
        """Excess mole fraction over background at points (and times), ppm."""
        return self.excess_g_m3(north_m, east_m, up_m, t_s, ground_up_m) * self.ppm_per_g_m3

    def total_ppm(self, north_m, east_m, up_m, t_s=None) -> np.ndarray:
        """Background plus excess, ppm."""
        return self.config.background_ppm + self.excess_ppm(north_m, east_m, up_m, t_s)


def _ground_up_m(world, north_m: float, east_m: float) -> float:
    """Up coordinate (m above the world origin) of the ground top at a local point of the world."""
    vn = int(np.floor(north_m / world.voxel_m))
    ve = int(np.floor(east_m / world.voxel_m))
    x, y, _ = world.shape
    if not (0 <= vn < x and 0 <= ve < y):
        from lfscan_cli.errors import ConfigError

        raise ConfigError(
            f"gas source at north {north_m:g} m, east {east_m:g} m is outside the world "
            f"(0..{x * world.voxel_m:g} m north, 0..{y * world.voxel_m:g} m east)"
        )
    return float(world.ground_top_vox()[vn, ve]) * world.voxel_m


def voxel_mean_excess_ppm(plume: Plume, world, *, points: int = 4, times_s=None) -> np.ndarray:
    """(X, Y, Z) the plume's excess averaged over each voxel (Gauss-Legendre `points`^3), ppm.

    Occupied voxels are 0. `times_s` (1-D): average the unsteady plume over these times (the mean field
    a campaign sees); None: the steady plume.
    """
    gx, gw = np.polynomial.legendre.leggauss(points)
    off = (gx + 1.0) * 0.5  # in [0, 1] of a voxel
    wts = gw * 0.5
    x, y, z = world.shape
    vm = world.voxel_m
    free = ~world.occupied
    idx = np.argwhere(free)
    out = np.zeros(len(idx))
    times = [None] if times_s is None else list(np.asarray(times_s, dtype=np.float64))
    for t in times:
        for i, oi in enumerate(off):
            for j, oj in enumerate(off):
                for k, ok in enumerate(off):
                    w = wts[i] * wts[j] * wts[k]
                    out += w * plume.excess_ppm(
                        (idx[:, 0] + oi) * vm, (idx[:, 1] + oj) * vm, (idx[:, 2] + ok) * vm, t
                    )
    field = np.zeros((x, y, z))
    field[free] = out / len(times)
    return field


def gaussian_ppm(src, wind, n, e, u, *, s0sq: float, ppm_per_g_m3: float, sigma_theta_rad=None) -> np.ndarray:
    """The steady plume of `Plume.excess_ppm` with the parameters as arrays (one plume per row).

    `src` (K, S, 6): per source north_m, east_m, ground_up_m, height_m, rate_g_s, transport speed m/s;
    `wind` (K, >= 9): downwind unit (north, east), reference speed, Briggs ay, by, cy, az, bz, cz;
    points n, e, u (K, P) local metres. `sigma_theta_rad` (K,) or None: the mean plume of a wind
    direction that wanders by this standard deviation (Gifford's meandering plume: sigma_y^2 gains
    (sigma_theta x)^2, small angles). Returns the excess (K, P), ppm.
    """
    shape = np.broadcast_shapes(np.shape(n), np.shape(e), np.shape(u), (src.shape[0], 1))
    out = np.zeros(shape)
    n, e, u = (np.broadcast_to(v, shape) for v in (n, e, u))
    wn, we = wind[:, 0:1], wind[:, 1:2]
    st2 = None if sigma_theta_rad is None else (np.asarray(sigma_theta_rad, dtype=np.float64)[:, None]) ** 2
    for k in range(src.shape[1]):
        s = src[:, k]
        dn = n - s[:, 0:1]
        de = e - s[:, 1:2]
        x = dn * wn + de * we
        z = u - s[:, 2:3]
        ok = (x > 0) & (z >= 0)
        if not ok.any():
            continue
        # Only the points downwind and above ground (often a small part of a beam's nodes).
        row = np.nonzero(ok)[0]
        xs, zs = x[ok], z[ok]
        ys = (-dn * we + de * wn)[ok]
        ay, by, cy, az, bz, cz = (wind[row, i] for i in range(3, 9))
        sy = ay * xs * (1.0 + by * xs) ** cy
        sz = az * xs * (1.0 + bz * xs) ** cz
        sy2 = sy * sy + s0sq
        if st2 is not None:
            sy2 = sy2 + st2[row, 0] * xs * xs
        sz2 = sz * sz + s0sq
        h = s[row, 3]
        c = (
            s[row, 4]
            / (2.0 * np.pi * s[row, 5] * np.sqrt(sy2 * sz2))
            * np.exp(-0.5 * ys * ys / sy2)
            * (np.exp(-0.5 * (zs - h) ** 2 / sz2) + np.exp(-0.5 * (zs + h) ** 2 / sz2))
        )
        out[ok] += c
    return out * ppm_per_g_m3


def wind_row(wind) -> np.ndarray:
    """(10,) the `gaussian_ppm` wind parameters of a WindConfig (and its class index last)."""
    from lfscan_cli.gas.config import STABILITY_CLASSES

    wn, we = wind_to_unit(wind.from_deg)
    (ay, by, cy), (az, bz, cz) = _BRIGGS[wind.terrain][wind.stability]
    cls = STABILITY_CLASSES.index(wind.stability)
    return np.array([wn, we, wind.speed_mps, ay, by, cy, az, bz, cz, cls], dtype=np.float64)
