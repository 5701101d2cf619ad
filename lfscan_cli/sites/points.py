"""LiDAR point clouds (LAS/LAZ through laspy and lazrs) cropped to a box in its local frame."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfscan_cli.sites import crs as crsmod
from lfscan_cli.sites.box import Box
from lfscan_cli.sites.errors import SiteError

CHUNK_POINTS = 2_000_000
"""Points decoded per chunk (bounds memory on large files)."""
_VERTICAL_UNITS_KEY = 4099  # GeoTIFF VerticalUnitsGeoKey


@dataclass
class PointSet:
    """Points of one or more clouds inside a box, in the box's local frame."""

    north_m: np.ndarray
    """(P,) local north of each point, metres from the box origin."""
    east_m: np.ndarray
    """(P,) local east, metres."""
    up_m: np.ndarray
    """(P,) local up, metres above the origin's tangent plane at height 0 (ellipsoid)."""
    classification: np.ndarray
    """(P,) uint8 ASPRS class of each point."""
    sources: list[dict] = field(default_factory=list)
    """One entry per file read, for the import's `sources`."""


def read_points(path: Path, box: Box, *, crs_option=None, z_option_m: float | None = None) -> PointSet:
    """Read a LAS/LAZ file and keep the points inside the box (x, y, z transformed with pyproj/pymap3d).

    The file's CRS comes from its WKT or GeoTIFF VLRs (`--crs` when it has none); z is converted by
    the vertical unit the file declares (GeoTIFF VerticalUnitsGeoKey or a compound CRS), else
    `--z-unit`, else the horizontal unit (LAS files keep z in the unit of x and y). Points are first
    cropped by the box's bounds in the file's CRS, then exactly in the local frame.
    """
    import laspy
    from laspy.errors import LaspyException

    try:
        reader = laspy.open(str(path))
    except FileNotFoundError:
        raise SiteError(f"--points {path}: file not found") from None
    except (LaspyException, OSError, ValueError) as e:
        raise SiteError(f"--points {path} is not a LAS/LAZ file laspy can read: {_one_line(e)}") from None
    with reader:
        header = reader.header
        try:
            file_crs = header.parse_crs()
        except Exception:  # noqa: BLE001 - an unreadable CRS VLR counts as no CRS (then --crs decides)
            file_crs = None
        icrs = crsmod.resolve(path, file_crs, crs_option, _vertical_unit(header), z_option_m)
        mins, maxs = header.mins, header.maxs
        file_bounds = crsmod.bounds_lonlat(path, icrs.crs, (mins[0], mins[1], maxs[0], maxs[1]))
        # The box's bounds in the file's CRS, padded: a cheap first crop before the exact transform.
        olon, olat = box.outline_lonlat(32)
        bx, by = crsmod.transform_checked(path, crsmod.from_wgs84(path, icrs.crs), olon, olat)
        if not (np.isfinite(bx).all() and np.isfinite(by).all()):
            raise SiteError(f"--points {path}: the box does not transform into the file's CRS")
        pad = 0.01 * max(bx.max() - bx.min(), by.max() - by.min()) + 1.0
        x0, x1, y0, y1 = bx.min() - pad, bx.max() + pad, by.min() - pad, by.max() + pad
        # Horizontal only (x, y -> lon, lat), heights kept as the file gives them: a 3-D datum
        # transformation would shift heights (0.4 m for NAD83(HARN)) that have no vertical datum, and
        # the DEM path keeps them too, so points and terrain stay consistent.
        to_ll = crsmod.to_wgs84(path, icrs.crs)
        parts: list[tuple[np.ndarray, ...]] = []
        total = 0
        try:
            for chunk in reader.chunk_iterator(CHUNK_POINTS):
                total += len(chunk)
                x = np.asarray(chunk.x, dtype=np.float64)
                y = np.asarray(chunk.y, dtype=np.float64)
                sel = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
                if not sel.any():
                    continue
                x, y = x[sel], y[sel]
                z = np.asarray(chunk.z, dtype=np.float64)[sel] * icrs.z_to_m
                cls = np.asarray(chunk.classification, dtype=np.uint8)[sel]
                lon, lat = crsmod.transform_checked(path, to_ll, x, y)
                n, e, u = box.to_ned(lon, lat, z)
                inside = box.in_box(n, e) & np.isfinite(u)
                parts.append((n[inside], e[inside], u[inside], cls[inside]))
        except LaspyException as e:
            raise SiteError(f"--points {path}: cannot decode its points: {_one_line(e)}") from None
    if parts:
        n, e, u, cls = (np.concatenate(a) for a in zip(*parts, strict=True))
    else:
        n = e = u = np.zeros(0)
        cls = np.zeros(0, dtype=np.uint8)
    if len(n) == 0:
        raise SiteError(
            f"--points {path} has no points in the box {_fmt_bounds(box.bounds_lonlat())} "
            f"(its {total:,} points cover {_fmt_bounds(file_bounds)})"
        )
    classes, counts = np.unique(cls, return_counts=True)
    source = {
        "path": str(path),
        "kind": "points",
        **icrs.describe(),
        "points_in_file": int(total),
        "points_in_box": int(len(n)),
        "classes_in_box": {str(int(c)): int(k) for c, k in zip(classes, counts, strict=True)},
        "bounds_lonlat": file_bounds,
    }
    return PointSet(n, e, u, cls, [source])


def concat(sets: list[PointSet]) -> PointSet:
    """All points of several PointSets in one."""
    return PointSet(
        np.concatenate([s.north_m for s in sets]),
        np.concatenate([s.east_m for s in sets]),
        np.concatenate([s.up_m for s in sets]),
        np.concatenate([s.classification for s in sets]),
        [src for s in sets for src in s.sources],
    )


def _vertical_unit(header) -> float | None:
    """Metres per z unit from the GeoTIFF VerticalUnitsGeoKey, if the file has one."""
    for vlr in header.vlrs:
        for key in getattr(vlr, "geo_keys", ()) or ():
            if key.id == _VERTICAL_UNITS_KEY and key.tiff_tag_location == 0:
                return crsmod.EPSG_UNIT_M.get(int(key.value_offset))
    return None


def _fmt_bounds(b) -> str:
    w, s, e, n = b
    return f"lon {w:.5f}..{e:.5f}, lat {s:.5f}..{n:.5f}"


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
