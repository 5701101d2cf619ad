"""Elevation rasters (DEM, DSM) sampled onto the columns of a box, with rasterio and pyproj."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.sites import crs as crsmod
from lfscan_cli.sites.box import Box
from lfscan_cli.sites.errors import SiteError

MAX_SUBSAMPLES = 8
"""Most sample points per column edge (so at most 64 per column)."""


@dataclass
class DemSample:
    """Ground heights of a box's columns from one raster."""

    ground_h_m: np.ndarray
    """(X, Y) float64: highest raster height under each column, metres (the file's heights x z unit)."""
    source: dict
    """What was read, for the import's `sources`."""


def read_dem(
    path: Path,
    box: Box,
    voxel_m: float,
    *,
    crs_option=None,
    z_option_m: float | None = None,
    fill_m: float = 20.0,
) -> DemSample:
    """Sample a one-band elevation raster at sub x sub points per column and keep each column's max.

    The sample points are placed in the box's local north/east grid and transformed into the raster's
    CRS with pyproj, so a north-up projected raster far from its central meridian is read rotated as
    it should be. Heights are bilinear between pixel centres. Nodata pixels are filled from their
    neighbours up to `fill_m` away (GDAL's inverse-distance fill); a column with no height left under
    it is refused, naming how many columns and where.
    """
    import rasterio
    from rasterio.errors import RasterioError
    from rasterio.windows import Window

    try:
        ds = rasterio.open(path)
    except (RasterioError, OSError) as e:
        raise SiteError(f"--dem {path} is not a raster rasterio can read: {_one_line(e)}") from None
    with ds:
        if ds.count != 1:
            raise SiteError(
                f"--dem {path} has {ds.count} bands; a DEM has one band of heights (is it an image?)"
            )
        dtype = np.dtype(ds.dtypes[0])
        if dtype.kind not in "iuf":
            raise SiteError(f"--dem {path} holds {dtype} values, not heights")
        file_crs = _pyproj_crs(ds.crs)
        unit = (ds.units or (None,))[0]
        z_declared = crsmod.unit_to_m(unit) if unit else None
        icrs = crsmod.resolve(path, file_crs, crs_option, z_declared, z_option_m)
        file_bounds = crsmod.bounds_lonlat(path, icrs.crs, tuple(ds.bounds))

        px_m = _pixel_m(ds, icrs.crs)
        sub = int(min(MAX_SUBSAMPLES, max(1, math.ceil(voxel_m / px_m - 1e-9))))
        lon, lat = box.column_lonlat(voxel_m, sub)
        x, y = crsmod.transform_checked(path, crsmod.from_wgs84(path, icrs.crs), lon.ravel(), lat.ravel())
        inv = ~ds.transform
        col = inv.a * x + inv.b * y + inv.c - 0.5  # pixel-centre coordinates
        row = inv.d * x + inv.e * y + inv.f - 0.5
        ok = np.isfinite(col) & np.isfinite(row)
        if not ok.any():
            raise SiteError(f"--dem {path}: the box does not transform into the raster's CRS")
        margin = 2 + int(math.ceil(fill_m / px_m))
        c0 = max(0, int(math.floor(col[ok].min())) - margin)
        c1 = min(ds.width, int(math.ceil(col[ok].max())) + margin + 1)
        r0 = max(0, int(math.floor(row[ok].min())) - margin)
        r1 = min(ds.height, int(math.ceil(row[ok].max())) + margin + 1)
        if c0 >= c1 or r0 >= r1:
            raise SiteError(
                f"the box {_fmt_bounds(box.bounds_lonlat())} is outside --dem {path}, which covers "
                f"{_fmt_bounds(file_bounds)}"
            )
        band = ds.read(1, window=Window(c0, r0, c1 - c0, r1 - r0), masked=True)
        size_px = [int(ds.width), int(ds.height)]

    data = np.ma.getdata(band).astype(np.float64)
    # Float sentinels like -3.4e38 may differ from the declared nodata in the last bit: treat any
    # magnitude beyond 1e30 as missing too.
    valid = ~np.ma.getmaskarray(band) & np.isfinite(data) & (np.abs(data) < 1e30)
    n_missing = int(np.count_nonzero(~valid))
    filled = 0
    if n_missing and fill_m > 0:
        from rasterio.fill import fillnodata

        dist_px = max(1.0, fill_m / px_m)
        mask = valid.astype(np.uint8)
        got = fillnodata(
            valid.astype(np.float32), mask=mask, max_search_distance=dist_px, smoothing_iterations=0
        )
        vals = fillnodata(
            np.where(valid, data, 0.0).astype(np.float32),
            mask=mask,
            max_search_distance=dist_px,
            smoothing_iterations=0,
        )
        now_valid = valid | (got > 0.5)
        filled = int(np.count_nonzero(now_valid & ~valid))
        data = np.where(valid, data, vals.astype(np.float64))
        valid = now_valid
    data = np.where(valid, data, np.nan)

    h = _bilinear(data, valid, row - r0, col - c0).reshape(lon.shape) * icrs.z_to_m
    missing = np.all(~np.isfinite(h), axis=(2, 3))
    if missing.any():
        i, j = np.argwhere(missing)[0]
        raise SiteError(
            f"--dem {path} has no height under {int(missing.sum())} of {missing.size} columns of the box "
            f"(first at lat {float(lat[i, j, 0, 0]):.6f}, lon {float(lon[i, j, 0, 0]):.6f}): the box reaches "
            f"outside the raster ({_fmt_bounds(file_bounds)}) or a nodata hole is wider than --fill-m {fill_m:g}"
        )
    ground = np.nanmax(h, axis=(2, 3))
    source = {
        "path": str(path),
        "kind": "dem",
        **icrs.describe(),
        "size_px": size_px,
        "pixel_m": px_m,
        "pixels_read": int(data.size),
        "pixels_nodata": n_missing,
        "pixels_filled": filled,
        "samples_per_column": sub * sub,
        "height_range_m": [float(ground.min()), float(ground.max())],
        "bounds_lonlat": file_bounds,
    }
    return DemSample(ground_h_m=ground, source=source)


def _bilinear(data: np.ndarray, valid: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Bilinear interpolation between pixel centres; missing neighbours drop out (weights renormalised).

    NaN where no neighbour of the four is valid (outside the raster or in an unfilled hole).
    """
    h, w = data.shape
    r = np.where(np.isfinite(r), r, -10.0)
    c = np.where(np.isfinite(c), c, -10.0)
    i0 = np.floor(r).astype(np.int64)
    j0 = np.floor(c).astype(np.int64)
    tr = r - i0
    tc = c - j0
    acc = np.zeros(r.shape)
    wsum = np.zeros(r.shape)
    for di, dj, wt in (
        (0, 0, (1 - tr) * (1 - tc)),
        (1, 0, tr * (1 - tc)),
        (0, 1, (1 - tr) * tc),
        (1, 1, tr * tc),
    ):
        ii = i0 + di
        jj = j0 + dj
        inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
        iic = np.clip(ii, 0, h - 1)
        jjc = np.clip(jj, 0, w - 1)
        use = inside & valid[iic, jjc]
        acc += np.where(use, wt * np.where(use, data[iic, jjc], 0.0), 0.0)
        wsum += np.where(use, wt, 0.0)
    out = np.full(r.shape, np.nan)
    good = wsum > 1e-6
    out[good] = acc[good] / wsum[good]
    return out


def _pixel_m(ds, crs) -> float:
    """Smaller pixel edge in metres (degrees converted at the raster's centre latitude)."""
    rx, ry = (abs(float(v)) for v in ds.res)
    hm = crsmod.horizontal_unit_m(crs)
    if hm is not None:
        return min(rx, ry) * hm
    lat = math.radians((ds.bounds.bottom + ds.bounds.top) / 2)
    return min(rx * 111_320.0 * max(math.cos(lat), 1e-3), ry * 110_574.0)


def _pyproj_crs(rio_crs):
    if rio_crs is None:
        return None
    from pyproj import CRS

    return CRS.from_wkt(rio_crs.to_wkt())


def _fmt_bounds(b) -> str:
    w, s, e, n = b
    return f"lon {w:.5f}..{e:.5f}, lat {s:.5f}..{n:.5f}"


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
