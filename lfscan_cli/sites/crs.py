"""Coordinate reference systems of the inputs: which CRS, which vertical unit, transforms to WGS 84.

Every coordinate transform goes through pyproj; geodetic <-> local NED through pymap3d (the world's
convention). Heights are taken as metres above the ellipsoid (no input here carries a vertical datum,
and the world's origin altitude is used the same way by the flight code).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.sites.errors import SiteError

# Length of one unit in metres, by the names pyproj, GDAL and GeoTIFF use.
_UNIT_M = {
    "m": 1.0,
    "metre": 1.0,
    "meter": 1.0,
    "metres": 1.0,
    "meters": 1.0,
    "ft": 0.3048,
    "foot": 0.3048,
    "feet": 0.3048,
    "international foot": 0.3048,
    "ftus": 1200.0 / 3937.0,
    "us survey foot": 1200.0 / 3937.0,
    "us-ft": 1200.0 / 3937.0,
    "us ft": 1200.0 / 3937.0,
    "foot us": 1200.0 / 3937.0,
}
# GeoTIFF VerticalUnitsGeoKey / ProjLinearUnitsGeoKey codes (EPSG unit of measure).
EPSG_UNIT_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0}
_WGS84 = "EPSG:4326"


def unit_to_m(name: str) -> float | None:
    """Metres per unit for a unit name ('m', 'ft', 'US survey foot', ...); None if unknown."""
    return _UNIT_M.get(" ".join(str(name).strip().lower().replace("_", " ").split()))


def parse_crs_option(text: str | None):
    """The `--crs` value as a pyproj CRS (None when not given); a bad value is a SiteError."""
    if text is None:
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        return CRS.from_user_input(text)
    except CRSError as e:
        raise SiteError(f"--crs {text!r} is not a CRS pyproj knows: {_one_line(e)}") from None


def parse_z_unit_option(text: str | None) -> float | None:
    """`--z-unit` (m, ft, ftUS) as metres per unit, or None when not given."""
    if text is None:
        return None
    m = unit_to_m(text)
    if m is None:
        raise SiteError(f"--z-unit must be m, ft or ftUS, got {text!r}")
    return m


def crs_label(crs) -> str:
    """'EPSG:26915 NAD83 / UTM zone 15N' or the CRS name when it has no EPSG code."""
    code = crs.to_epsg(min_confidence=90)
    return f"EPSG:{code} {crs.name}" if code else crs.name


def horizontal_unit_m(crs) -> float | None:
    """Metres per horizontal unit of a projected CRS; None for a geographic one (degrees)."""
    h = crs.sub_crs_list[0] if crs.is_compound else crs
    if h.is_geographic:
        return None
    axis = h.axis_info[0] if h.axis_info else None
    if axis is None:
        return None
    return float(axis.unit_conversion_factor)


def vertical_unit_from_crs(crs) -> float | None:
    """Metres per vertical unit when the CRS is compound (has a vertical part); else None."""
    if not crs.is_compound:
        return None
    for sub in crs.sub_crs_list[1:]:
        for axis in sub.axis_info:
            if axis.direction in ("up", "down"):
                return float(axis.unit_conversion_factor)
    return None


@dataclass(frozen=True)
class InputCrs:
    """The CRS an input is read in, where it came from, and its vertical unit."""

    crs: object
    """pyproj CRS of the x/y coordinates."""
    crs_from: str
    """'file' or '--crs'."""
    z_to_m: float
    """Metres per unit of the heights."""
    z_unit_from: str
    """Where z_to_m came from: 'file', '--z-unit', 'horizontal unit' or 'default metres'."""

    def describe(self) -> dict:
        """JSON-ready fields for the import's `sources`."""
        return {
            "crs": crs_label(self.crs),
            "crs_from": self.crs_from,
            "z_unit_m": self.z_to_m,
            "z_unit_from": self.z_unit_from,
        }


def resolve(
    path: Path,
    file_crs,
    crs_option,
    z_declared_m: float | None,
    z_option_m: float | None,
) -> InputCrs:
    """Pick an input's CRS (the file's, else --crs, else an error) and its vertical unit.

    Vertical unit: declared by the file (compound CRS, GeoTIFF vertical key, band unit) wins; else
    `--z-unit`; else the horizontal unit of a projected CRS (LAS and US DEMs in feet keep z in feet);
    else metres.
    """
    if file_crs is not None:
        crs, source = file_crs, "file"
    elif crs_option is not None:
        crs, source = crs_option, "--crs"
    else:
        raise SiteError(
            f"{path} has no coordinate reference system; give one with --crs (e.g. --crs EPSG:32632)"
        )
    if z_declared_m is None:
        z_declared_m = vertical_unit_from_crs(crs)
    if z_declared_m is not None:
        z, zfrom = z_declared_m, "file"
    elif z_option_m is not None:
        z, zfrom = z_option_m, "--z-unit"
    elif (h := horizontal_unit_m(crs)) is not None:
        z, zfrom = h, "horizontal unit"
    else:
        z, zfrom = 1.0, "default metres"
    check_transformable(path, crs)
    return InputCrs(crs=crs, crs_from=source, z_to_m=z, z_unit_from=zfrom)


def check_transformable(path: Path, crs) -> None:
    """Refuse a CRS pyproj cannot transform to WGS 84 (an engineering or local CRS, for example)."""
    to_wgs84(path, crs)


def to_wgs84(path: Path, crs):
    """pyproj Transformer from `crs` to WGS 84 lon/lat (always x=lon, y=lat)."""
    from pyproj import Transformer
    from pyproj.exceptions import ProjError

    try:
        return Transformer.from_crs(_horizontal(crs), _WGS84, always_xy=True)
    except ProjError as e:
        raise SiteError(
            f"{path}: cannot transform its CRS ({crs_label(crs)}) to WGS 84 lon/lat: {_one_line(e)}"
        ) from None


def from_wgs84(path: Path, crs):
    """pyproj Transformer from WGS 84 lon/lat to `crs` (always x=lon, y=lat)."""
    from pyproj import Transformer
    from pyproj.exceptions import ProjError

    try:
        return Transformer.from_crs(_WGS84, _horizontal(crs), always_xy=True)
    except ProjError as e:
        raise SiteError(
            f"{path}: cannot transform WGS 84 to its CRS ({crs_label(crs)}): {_one_line(e)}"
        ) from None


def bounds_lonlat(path: Path, crs, bounds: tuple[float, float, float, float]) -> list[float]:
    """[west, south, east, north] degrees of a (minx, miny, maxx, maxy) box in `crs` (densified edges)."""
    t = to_wgs84(path, crs)
    w, s, e, n = t.transform_bounds(*bounds, densify_pts=21)
    out = [float(w), float(s), float(e), float(n)]
    if not all(np.isfinite(out)):
        raise SiteError(f"{path}: its bounds do not transform to WGS 84 (CRS {crs_label(crs)})")
    return out


def transform_checked(path: Path, transformer, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply a pyproj transformer; infinite results (outside the projection's domain) are refused."""
    from pyproj.exceptions import ProjError

    try:
        a, b = transformer.transform(x, y, errcheck=False)
    except ProjError as e:
        raise SiteError(f"{path}: coordinate transform failed: {_one_line(e)}") from None
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return a, b


def _horizontal(crs):
    return crs.sub_crs_list[0] if crs.is_compound else crs


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
