"""Voxel worlds: occupancy grid, frames (voxel <-> local NED <-> geodetic), generation, .npz files.

Frames (DESIGN.md): `occupied[n, e, u]` with axis 0 north, axis 1 east, axis 2 up; index (0, 0, 0)
is the south-west-bottom voxel. The world's geodetic origin `origin_lla` is the latitude, longitude
(degrees) and altitude AMSL (metres) of the min corner of voxel (0, 0, 0). A voxel's centre is at
local NED metres `north_m = (n + 0.5) * voxel_m`, `east_m = (e + 0.5) * voxel_m`,
`down_m = -(u + 0.5) * voxel_m` from that origin; NED <-> geodetic goes through pymap3d.
"""

from __future__ import annotations

import hashlib
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.errors import WorldError

WORLD_FORMAT_VERSION = 1
MAX_VOXELS = 1 << 26
"""Largest generated world, voxels (64 Mi: 64 MB of occupancy, e.g. 1024 x 1024 x 64)."""
VOXEL_M_MIN, VOXEL_M_MAX = 1e-3, 1e4
"""Voxel edges a world may have, metres (a file's 1e308 would overflow every distance)."""


@dataclass
class WorldConfig:
    """Procedural world parameters (all sizes in voxels unless the name says otherwise)."""

    TABLE: ClassVar[str] = "world"

    size_n_vox: int = setting(32, ge=4, le=1024)
    """Grid size along north (axis 0), voxels."""
    size_e_vox: int = setting(32, ge=4, le=1024)
    """Grid size along east (axis 1), voxels."""
    size_u_vox: int = setting(16, ge=4, le=1024)
    """Grid size along up (axis 2), voxels."""
    voxel_m: float = setting(4.0, ge=0.01, le=1000.0)
    """Voxel edge length, metres."""
    ground_base_vox: int = setting(1, ge=1, le=1023)
    """Lowest terrain height (solid layers at every column), voxels; at least 1."""
    hill_height_vox: float = setting(5.0, ge=0.0, le=1024.0)
    """Maximum terrain relief above the base, voxels (0 = flat)."""
    hill_scale_vox: float = setting(12.0, gt=0.0, le=1e6)
    """Horizontal wavelength of the hills, voxels (larger = smoother)."""
    tree_density: float = setting(0.02, ge=0.0, le=1.0)
    """Trees per ground column (0.02 on 32 x 32 = about 20 trees)."""
    tree_height_vox: tuple[int, int] = setting((2, 5), ge=1, le=1024)
    """Tree height above the ground (trunk plus crown), inclusive min and max, voxels."""
    tree_crown_radius_vox: int = setting(1, ge=0, le=64)
    """Crown half-width (Chebyshev radius) of a tree, voxels."""
    building_density: float = setting(0.004, ge=0.0, le=1.0)
    """Buildings per ground column (0.004 on 32 x 32 = about 4 buildings)."""
    building_size_vox: tuple[int, int] = setting((2, 5), ge=1, le=1024)
    """Building footprint edge, inclusive min and max, voxels."""
    building_height_vox: tuple[int, int] = setting((2, 7), ge=1, le=1024)
    """Building height above its lowest ground column, inclusive min and max, voxels."""
    clear_top_vox: int = setting(3, ge=1, le=1023)
    """Top layers kept free of terrain and obstacles so the pair can always fly over, voxels."""
    origin_lat_deg: float = setting(47.397742, ge=-90.0, le=90.0)
    """Latitude of the min corner of voxel (0, 0, 0), degrees (WGS84)."""
    origin_lon_deg: float = setting(8.545594, ge=-180.0, le=180.0)
    """Longitude of the min corner of voxel (0, 0, 0), degrees (WGS84)."""
    origin_alt_m: float = setting(488.0, ge=-1000.0, le=10000.0)
    """Altitude AMSL of the min corner of voxel (0, 0, 0), metres."""

    def __post_init__(self) -> None:
        check(self)  # types, NaN/inf (inf would overflow the integer heights) and the ranges above
        n_vox = self.size_n_vox * self.size_e_vox * self.size_u_vox
        if n_vox > MAX_VOXELS:
            # 1024^3 would need gigabytes per world (and the env holds a pool of them).
            raise invalid(
                self,
                "size_n_vox x size_e_vox x size_u_vox",
                f"= {self.size_n_vox} x {self.size_e_vox} x {self.size_u_vox} = {n_vox:,} voxels is more "
                f"than {MAX_VOXELS:,}; use fewer or larger voxels",
            )
        if self.ground_base_vox + self.clear_top_vox >= self.size_u_vox:
            raise invalid(
                self,
                "size_u_vox",
                f"must exceed ground_base_vox ({self.ground_base_vox}) + clear_top_vox ({self.clear_top_vox}) "
                f"to leave layers for terrain and flight, got size_u_vox ({self.size_u_vox})",
            )
        for name in ("tree_height_vox", "building_size_vox", "building_height_vox"):
            lo, hi = getattr(self, name)
            if hi < lo:
                raise invalid(self, name, f"must be [min, max] with min <= max, got {[lo, hi]}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (X, Y, Z) = (north, east, up) voxels."""
        return (self.size_n_vox, self.size_e_vox, self.size_u_vox)

    @property
    def origin_lla(self) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m AMSL) of the min corner of voxel (0, 0, 0)."""
        return (self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m)


@dataclass
class World:
    """A voxel world: occupancy, voxel edge and geodetic origin (see the module docstring for frames)."""

    occupied: np.ndarray
    """(X, Y, Z) bool, axes north, east, up: True where terrain or an obstacle is."""
    voxel_m: float
    """Voxel edge, metres."""
    origin_lla: tuple[float, float, float] = field(default=(47.397742, 8.545594, 488.0))
    """(lat_deg, lon_deg, alt_m AMSL) of the min corner of voxel (0, 0, 0)."""

    def __post_init__(self) -> None:
        occ = self.occupied
        if not isinstance(occ, np.ndarray) or occ.dtype != np.bool_ or occ.ndim != 3:
            raise WorldError("world occupancy must be a 3-D bool array (north, east, up)")
        if min(occ.shape) < 1:
            raise WorldError(f"world occupancy has an empty axis: shape {occ.shape}")
        try:
            v = float(self.voxel_m)
        except (TypeError, ValueError, OverflowError):
            v = float("nan")
        if not (math.isfinite(v) and VOXEL_M_MIN <= v <= VOXEL_M_MAX):
            raise WorldError(f"voxel_m must be {VOXEL_M_MIN:g}..{VOXEL_M_MAX:g} metres, got {self.voxel_m!r}")
        self.voxel_m = v
        lla = tuple(float(x) for x in self.origin_lla)
        if len(lla) != 3 or not all(math.isfinite(x) for x in lla):
            raise WorldError("origin_lla must be three finite numbers (lat_deg, lon_deg, alt_m)")
        if not (-90.0 <= lla[0] <= 90.0 and -180.0 <= lla[1] <= 180.0):
            raise WorldError(f"origin_lla latitude/longitude out of range: {lla[:2]}")
        if not -12_000.0 <= lla[2] <= 100_000.0:
            raise WorldError(f"origin_lla altitude must be -12000..100000 m AMSL, got {lla[2]!r}")
        self.origin_lla = lla  # type: ignore[assignment]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(X, Y, Z) voxels along north, east, up."""
        return tuple(int(s) for s in self.occupied.shape)  # type: ignore[return-value]

    @property
    def free_count(self) -> int:
        """Number of free voxels."""
        return int(self.occupied.size - np.count_nonzero(self.occupied))

    @property
    def free_volume_m3(self) -> float:
        """Free volume, cubic metres."""
        return self.free_count * self.voxel_m**3

    @property
    def obstacle_fraction(self) -> float:
        """Fraction of voxels that are occupied."""
        return float(np.count_nonzero(self.occupied)) / float(self.occupied.size)

    def digest(self) -> str:
        """SHA-256 of the shape, voxel edge, origin and occupancy bits (identifies a world exactly)."""
        h = hashlib.sha256()
        h.update(np.asarray(self.shape, dtype="<i8").tobytes())
        h.update(np.asarray([self.voxel_m, *self.origin_lla], dtype="<f8").tobytes())
        h.update(np.packbits(self.occupied, axis=None).tobytes())
        return h.hexdigest()

    def ground_top_vox(self) -> np.ndarray:
        """(X, Y) int64: per column, 1 + the up index of its highest occupied voxel (0 if none).

        That is the lowest voxel of the column with free sky above it (trees and buildings count as
        ground here); it equals Z when the column is occupied to the top.
        """
        z = self.occupied.shape[2]
        any_occ = self.occupied.any(axis=2)
        # argmax on the reversed column finds the highest occupied voxel.
        top = z - np.argmax(self.occupied[:, :, ::-1], axis=2)
        return np.where(any_occ, top, 0).astype(np.int64)

    def in_grid(self, idx: np.ndarray) -> np.ndarray:
        """Bool (...,): whether voxel indices (..., 3) lie inside the grid."""
        idx = np.asarray(idx)
        shape = np.asarray(self.shape)
        return np.all((idx >= 0) & (idx < shape), axis=-1)

    def is_free(self, idx: np.ndarray) -> np.ndarray:
        """Bool (...,): voxel inside the grid and not occupied (outside counts as not free)."""
        idx = np.asarray(idx, dtype=np.int64)
        inside = self.in_grid(idx)
        clipped = np.clip(idx, 0, np.asarray(self.shape) - 1)
        occ = self.occupied[clipped[..., 0], clipped[..., 1], clipped[..., 2]]
        return inside & ~occ

    def voxel_center_ned(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel centre(s) as local NED metres from the origin: (north_m, east_m, down_m)."""
        idx = np.asarray(idx, dtype=np.float64)
        north_m = (idx[..., 0] + 0.5) * self.voxel_m
        east_m = (idx[..., 1] + 0.5) * self.voxel_m
        down_m = -(idx[..., 2] + 0.5) * self.voxel_m
        return north_m, east_m, down_m

    def ned_to_voxel(self, north_m, east_m, down_m) -> np.ndarray:
        """Voxel index (..., 3) int64 containing local NED point(s); may be outside (see `in_grid`)."""
        n = np.floor(np.asarray(north_m, dtype=np.float64) / self.voxel_m)
        e = np.floor(np.asarray(east_m, dtype=np.float64) / self.voxel_m)
        u = np.floor(-np.asarray(down_m, dtype=np.float64) / self.voxel_m)
        return np.stack(np.broadcast_arrays(n, e, u), axis=-1).astype(np.int64)

    def voxel_to_lla(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel centre(s) as geodetic (lat_deg, lon_deg, alt_m AMSL), WGS84, via pymap3d."""
        import pymap3d

        n, e, d = self.voxel_center_ned(idx)
        lat0, lon0, alt0 = self.origin_lla
        return pymap3d.ned2geodetic(n, e, d, lat0, lon0, alt0)

    def lla_to_ned(self, lat_deg, lon_deg, alt_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Geodetic point(s) as local NED metres (north_m, east_m, down_m) from the origin, via pymap3d."""
        import pymap3d

        lat0, lon0, alt0 = self.origin_lla
        return pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, lat0, lon0, alt0)

    def lla_to_voxel(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """Voxel index (..., 3) int64 containing geodetic point(s); may be outside the grid."""
        n, e, d = self.lla_to_ned(lat_deg, lon_deg, alt_m)
        return self.ned_to_voxel(n, e, d)


# --- generation -------------------------------------------------------------------------------------


def _smooth_noise(rng: np.random.Generator, nx: int, ny: int, scale: float) -> np.ndarray:
    """(nx, ny) value noise in [0, 1]: uniform lattice values, smoothstep-interpolated.

    Only uniform draws and + - * / floor are used, so the result is bit-identical on any IEEE machine
    (no libm transcendental functions, whose last bit may differ between platforms).
    """
    gx = int(nx / scale) + 2
    gy = int(ny / scale) + 2
    lattice = rng.random((gx, gy))
    xs = np.arange(nx, dtype=np.float64) / scale
    ys = np.arange(ny, dtype=np.float64) / scale
    ix = np.floor(xs).astype(np.int64)
    iy = np.floor(ys).astype(np.int64)
    tx = xs - ix
    ty = ys - iy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    a = lattice[ix[:, None], iy[None, :]]
    b = lattice[ix[:, None] + 1, iy[None, :]]
    c = lattice[ix[:, None], iy[None, :] + 1]
    d = lattice[ix[:, None] + 1, iy[None, :] + 1]
    top = a + (b - a) * tx[:, None]
    bot = c + (d - c) * tx[:, None]
    return top + (bot - top) * ty[None, :]


def generate_world(config: WorldConfig, seed: int) -> World:
    """A procedural world: smooth terrain heightmap, then trees and buildings on it.

    Deterministic: the same config and seed give the same occupancy on any machine (one
    `np.random.default_rng(seed)` drives everything; only integer draws, uniform draws and exact
    arithmetic are used). The top `clear_top_vox` layers are always free.
    """
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise WorldError(f"world seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    nx, ny, nz = config.shape
    max_top = nz - config.clear_top_vox  # highest allowed occupied layer count per column

    # Two octaves of value noise: broad hills plus half-scale detail.
    h = _smooth_noise(rng, nx, ny, config.hill_scale_vox) + 0.5 * _smooth_noise(
        rng, nx, ny, max(config.hill_scale_vox / 2.0, 1.0)
    )
    h = h / 1.5
    heights = config.ground_base_vox + np.floor(config.hill_height_vox * h).astype(np.int64)
    heights = np.clip(heights, 1, max_top)

    u = np.arange(nz, dtype=np.int64)
    occupied = u[None, None, :] < heights[:, :, None]

    # Buildings: axis-aligned boxes standing on the lowest ground of their footprint.
    n_build = int(round(config.building_density * nx * ny))
    bmin, bmax = config.building_size_vox
    hmin, hmax = config.building_height_vox
    for _ in range(n_build):
        sn = int(rng.integers(bmin, bmax + 1))
        se = int(rng.integers(bmin, bmax + 1))
        n0 = int(rng.integers(0, max(nx - sn, 0) + 1))
        e0 = int(rng.integers(0, max(ny - se, 0) + 1))
        bh = int(rng.integers(hmin, hmax + 1))
        base = int(heights[n0 : n0 + sn, e0 : e0 + se].min())
        top = min(base + bh, max_top)
        occupied[n0 : n0 + sn, e0 : e0 + se, :top] = True

    # Trees: a one-voxel trunk with a cubic crown at its top.
    n_trees = int(round(config.tree_density * nx * ny))
    tmin, tmax = config.tree_height_vox
    r = config.tree_crown_radius_vox
    for _ in range(n_trees):
        tn = int(rng.integers(0, nx))
        te = int(rng.integers(0, ny))
        th = int(rng.integers(tmin, tmax + 1))
        col = occupied[tn, te]
        ground = int(nz - np.argmax(col[::-1])) if col.any() else 0
        top = min(ground + th, max_top)
        if top <= ground:
            continue
        occupied[tn, te, ground:top] = True
        crown_lo = max(top - 1 - r, ground)
        occupied[
            max(tn - r, 0) : min(tn + r + 1, nx),
            max(te - r, 0) : min(te + r + 1, ny),
            crown_lo:top,
        ] = True

    return World(occupied=occupied, voxel_m=float(config.voxel_m), origin_lla=config.origin_lla)


# --- files ------------------------------------------------------------------------------------------


def save_world(world: World, path: str | Path) -> Path:
    """Write `world` as a compressed .npz (occupied, voxel_m, origin_lla, format_version), atomically."""
    from lfscan_cli.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        occupied=world.occupied.astype(np.bool_),
        voxel_m=np.float64(world.voxel_m),
        origin_lla=np.asarray(world.origin_lla, dtype=np.float64),
        format_version=np.int64(WORLD_FORMAT_VERSION),
    )
    try:
        return atomic_write_bytes(path, buf.getvalue())
    except OSError as e:
        raise WorldError(f"cannot write world file {path}: {e.strerror or e}") from None


def load_world(path: str | Path) -> World:
    """Read a world .npz; anything missing, malformed, of the wrong dtype or shape is a WorldError.

    Never unpickles, and checks every array's declared size against MAX_VOXELS before reading it
    (a small zip of zeros can declare gigabytes).
    """
    from lfscan_cli.world.npz import read_npz

    p = Path(path)
    z = read_npz(
        p, ("occupied", "voxel_m", "origin_lla"), max_bytes=MAX_VOXELS, error=WorldError, what="world file"
    )
    missing = [k for k in ("occupied", "voxel_m", "origin_lla") if k not in z]
    if missing:
        raise WorldError(f"world file {p} lacks {', '.join(missing)}")
    occ, voxel_m, origin = z["occupied"], z["voxel_m"], z["origin_lla"]
    if occ.dtype != np.bool_:
        raise WorldError(f"world file {p}: occupied must be bool, got {occ.dtype}")
    if occ.ndim != 3 or min(occ.shape) < 1:
        raise WorldError(f"world file {p}: occupied must be a non-empty 3-D array, got shape {occ.shape}")
    if voxel_m.shape != () or voxel_m.dtype.kind not in "fiu":
        raise WorldError(f"world file {p}: voxel_m must be one number")
    if origin.shape != (3,) or origin.dtype.kind not in "fiu":
        raise WorldError(f"world file {p}: origin_lla must be 3 numbers (lat_deg, lon_deg, alt_m)")
    try:
        return World(
            occupied=np.ascontiguousarray(occ), voxel_m=float(voxel_m), origin_lla=tuple(origin.tolist())
        )
    except WorldError as e:
        raise WorldError(f"world file {p}: {e}") from None


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
