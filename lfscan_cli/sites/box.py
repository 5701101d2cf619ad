"""The box to import: a south-west origin and a north/east extent in the origin's local tangent plane."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lfscan_cli.sites.errors import SiteError


@dataclass(frozen=True)
class Box:
    """Horizontal extent of an imported world: origin (the grid's south-west corner) and size."""

    origin_lat_deg: float
    """Latitude of the south-west corner (min corner of voxel column (0, 0)), degrees WGS 84."""
    origin_lon_deg: float
    """Longitude of the south-west corner, degrees WGS 84."""
    size_n_m: float
    """Extent along the origin's local north axis, metres."""
    size_e_m: float
    """Extent along the origin's local east axis, metres."""

    @classmethod
    def from_bbox(cls, south: float, west: float, north: float, east: float) -> Box:
        """The grid covering a lon/lat box: origin at (south, west), the far corners inside the extent."""
        import pymap3d

        vals = (south, west, north, east)
        if not all(math.isfinite(v) for v in vals):
            raise SiteError(f"--bbox needs four finite numbers S,W,N,E, got {vals}")
        if not (-90 <= south < north <= 90):
            raise SiteError(f"--bbox: south {south} must be below north {north}, both within -90..90")
        if not (-180 <= west < east <= 180):
            raise SiteError(f"--bbox: west {west} must be left of east {east}, both within -180..180")
        lat = np.array([north, north, south])
        lon = np.array([west, east, east])
        n, e, _ = pymap3d.geodetic2ned(lat, lon, 0.0, south, west, 0.0)
        return cls(south, west, float(max(n[0], n[1])), float(max(e[1], e[2])))

    @classmethod
    def from_center(cls, lat: float, lon: float, size_n_m: float, size_e_m: float) -> Box:
        """A box of size_n_m x size_e_m centred on (lat, lon)."""
        import pymap3d

        if not all(math.isfinite(v) for v in (lat, lon, size_n_m, size_e_m)):
            raise SiteError("--center and --size-m need finite numbers")
        if not (-90 < lat < 90 and -180 <= lon <= 180):
            raise SiteError(f"--center {lat},{lon} is not a latitude,longitude")
        if size_n_m <= 0 or size_e_m <= 0:
            raise SiteError(f"--size-m must be two positive lengths NORTH,EAST, got {size_n_m},{size_e_m}")
        lat0, lon0, _ = pymap3d.ned2geodetic(-size_n_m / 2, -size_e_m / 2, 0.0, lat, lon, 0.0)
        return cls(float(lat0), float(lon0), float(size_n_m), float(size_e_m))

    def shape(self, voxel_m: float) -> tuple[int, int]:
        """(X, Y) columns along north and east covering the box."""
        return (
            max(1, math.ceil(self.size_n_m / voxel_m - 1e-9)),
            max(1, math.ceil(self.size_e_m / voxel_m - 1e-9)),
        )

    def column_lonlat(self, voxel_m: float, sub: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Lon, lat (degrees) of `sub` x `sub` evenly spread sample points in every column.

        Shape (X, Y, sub, sub); with sub = 1 the column centres. Goes through pymap3d (local NED ->
        geodetic at the origin's tangent plane), so grid convergence of any projected input is
        handled by transforming these points into the input's CRS, never by assuming north-up.
        """
        import pymap3d

        x, y = self.shape(voxel_m)
        off = (np.arange(sub) + 0.5) / sub
        n = (np.arange(x)[:, None] + off[None, :]) * voxel_m  # (X, sub)
        e = (np.arange(y)[:, None] + off[None, :]) * voxel_m  # (Y, sub)
        nn = np.broadcast_to(n[:, None, :, None], (x, y, sub, sub))
        ee = np.broadcast_to(e[None, :, None, :], (x, y, sub, sub))
        lat, lon, _ = pymap3d.ned2geodetic(nn, ee, 0.0, self.origin_lat_deg, self.origin_lon_deg, 0.0)
        return np.asarray(lon), np.asarray(lat)

    def outline_lonlat(self, per_edge: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """Lon, lat of points along the box's boundary (for bounding it in another CRS)."""
        import pymap3d

        t = np.linspace(0.0, 1.0, per_edge)
        n = np.concatenate([t * 0, t, t * 0 + 1, 1 - t]) * self.size_n_m
        e = np.concatenate([t, t * 0 + 1, 1 - t, t * 0]) * self.size_e_m
        lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, self.origin_lat_deg, self.origin_lon_deg, 0.0)
        return np.asarray(lon), np.asarray(lat)

    def bounds_lonlat(self) -> list[float]:
        """[west, south, east, north] degrees of the box."""
        lon, lat = self.outline_lonlat()
        return [float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())]

    def to_ned(self, lon: np.ndarray, lat: np.ndarray, h_m: np.ndarray | float = 0.0):
        """Geodetic points -> (north_m, east_m, up_m) in the origin's tangent plane (origin height 0)."""
        import pymap3d

        n, e, d = pymap3d.geodetic2ned(lat, lon, h_m, self.origin_lat_deg, self.origin_lon_deg, 0.0)
        return np.asarray(n), np.asarray(e), -np.asarray(d)

    def in_box(self, north_m: np.ndarray, east_m: np.ndarray) -> np.ndarray:
        """Bool: local points inside the box's extent."""
        return (north_m >= 0) & (north_m < self.size_n_m) & (east_m >= 0) & (east_m < self.size_e_m)

    def snapped(self, voxel_m: float) -> Box:
        """The same origin with the extent rounded up to whole voxels (the grid's real extent)."""
        x, y = self.shape(voxel_m)
        return Box(self.origin_lat_deg, self.origin_lon_deg, x * voxel_m, y * voxel_m)
