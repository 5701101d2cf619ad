"""Building footprints (GeoJSON, GeoPackage, shapefile, ... through geopandas/pyogrio) in a box's frame."""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.sites import crs as crsmod
from lfscan_cli.sites.box import Box
from lfscan_cli.sites.errors import SiteError

_LENGTH = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*(m|metres?|meters?|ft|feet|foot|')?\s*$", re.I)


@dataclass
class Footprints:
    """Building polygons in local (east_m, north_m) coordinates of a box, with their heights."""

    polygons: list
    """shapely Polygon/MultiPolygon per building, x = east_m, y = north_m from the box origin."""
    height_m: np.ndarray
    """(B,) height of each building above the lowest ground under it, metres."""
    source: dict
    """What was read, for the import's `sources`."""


def parse_length_m(value) -> float | None:
    """A height attribute as metres: 12, 12.5, '12', '12 m', '40 ft', "40'" (None if unusable)."""
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, int | float | np.integer | np.floating):
        v = float(value)
        return v if math.isfinite(v) and v > 0 else None
    m = _LENGTH.match(str(value))
    if not m:
        return None
    v = float(m.group(1))
    unit = (m.group(2) or "m").lower()
    if unit in ("ft", "feet", "foot", "'"):
        v *= 0.3048
    return v if v > 0 else None


def read_footprints(
    path: Path,
    box: Box,
    *,
    crs_option=None,
    default_height_m: float = 10.0,
    level_m: float = 3.0,
) -> Footprints:
    """Read footprint polygons, keep those touching the box, and give each a height.

    Height: the `height` attribute (metres, or with a unit), else `building:levels` x `level_m`,
    else `default_height_m`. The CRS is the file's (a shapefile's .prj, a GeoJSON `crs` member or
    WGS 84), else `--crs`.
    """
    import geopandas as gpd
    import shapely

    if not Path(path).exists():
        raise SiteError(f"--buildings {path}: file not found")
    try:
        with warnings.catch_warnings():
            # GDAL's complaints about a damaged feature ("Unsupported geometry type") come back as
            # the SiteError below or as features without shapes; they are not a second stderr line.
            warnings.simplefilter("ignore", RuntimeWarning)
            gdf = gpd.read_file(path)
    except Exception as e:  # noqa: BLE001 - pyogrio/GDAL raise several types for unreadable files
        raise SiteError(f"--buildings {path} is not a vector file GDAL can read: {_one_line(e)}") from None
    n_features = len(gdf)
    if "geometry" not in gdf or gdf.geometry.isna().all():
        raise SiteError(f"--buildings {path} has no geometry ({n_features} features without shapes)")
    geom = gdf.geometry
    poly = ~geom.isna() & ~geom.is_empty & geom.geom_type.isin(["Polygon", "MultiPolygon"])  # notna() warns
    if not poly.any():
        kinds = sorted({str(t) for t in geom.geom_type.dropna().unique()})
        raise SiteError(
            f"--buildings {path} has no polygon footprints ({n_features} features; geometry types: "
            f"{', '.join(kinds) or 'none'})"
        )
    gdf = gdf[poly]
    icrs = crsmod.resolve(path, gdf.crs, crs_option, None, None)
    file_bounds = crsmod.bounds_lonlat(path, icrs.crs, tuple(float(v) for v in gdf.total_bounds))
    to_ll = crsmod.to_wgs84(path, icrs.crs)

    def to_local(xy: np.ndarray) -> np.ndarray:
        lon, lat = crsmod.transform_checked(path, to_ll, xy[:, 0], xy[:, 1])
        n, e, _ = box.to_ned(lon, lat, 0.0)
        return np.stack([e, n], axis=1)

    local = shapely.transform(np.asarray(gdf.geometry.values), to_local)
    local = shapely.make_valid(local)
    rect = shapely.box(0.0, 0.0, box.size_e_m, box.size_n_m)
    hit = shapely.intersects(local, rect)
    if not hit.any():
        raise SiteError(
            f"--buildings {path} has no footprint in the box {_fmt_bounds(box.bounds_lonlat())} "
            f"(its {n_features} features cover {_fmt_bounds(file_bounds)})"
        )
    heights = np.full(len(gdf), np.nan)
    origin = np.array(["default"] * len(gdf), dtype=object)
    if "height" in gdf:
        hv = np.array([parse_length_m(v) for v in gdf["height"]], dtype=object)
        good = np.array([v is not None for v in hv])
        heights[good] = hv[good].astype(float)
        origin[good] = "height"
    if "building:levels" in gdf:
        lv = np.array([parse_length_m(v) for v in gdf["building:levels"]], dtype=object)
        good = np.isnan(heights) & np.array([v is not None for v in lv])
        heights[good] = lv[good].astype(float) * level_m
        origin[good] = "building:levels"
    heights[np.isnan(heights)] = default_height_m
    heights, origin, local = heights[hit], origin[hit], local[hit]
    kinds, counts = np.unique(origin.astype(str), return_counts=True)
    source = {
        "path": str(path),
        "kind": "footprints",
        **icrs.describe(),
        "features_in_file": int(n_features),
        "footprints_in_box": int(hit.sum()),
        "height_from": {str(k): int(c) for k, c in zip(kinds, counts, strict=True)},
        "height_range_m": [float(heights.min()), float(heights.max())],
        "bounds_lonlat": file_bounds,
    }
    return Footprints(list(local), heights, source)


def _fmt_bounds(b) -> str:
    w, s, e, n = b
    return f"lon {w:.5f}..{e:.5f}, lat {s:.5f}..{n:.5f}"


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
