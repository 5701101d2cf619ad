"""Frames: a UTM raster far from its central meridian is read rotated (grid convergence), feet are metres."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from pyproj import Transformer
from rasterio.transform import from_origin

from lfscan_cli.sites import Box, ImportConfig, import_site
from tests.sites.conftest import column_centres_lonlat, surface_alt_m


def _ramp_raster(
    path, epsg: int, x0: float, y0: float, slope: float, px: float = 1.0, n: int = 600, unit=None
):
    """A north-up raster whose height rises along the CRS's x axis (grid easting) only."""
    xs = x0 + (np.arange(n) + 0.5) * px
    h = np.tile(100.0 + slope * (xs - x0), (n, 1)).astype(np.float32)
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=n,
        height=n,
        count=1,
        dtype="float32",
        crs=f"EPSG:{epsg}",
        transform=from_origin(x0, y0 + n * px, px, px),
    ) as ds:
        ds.write(h, 1)
        if unit:
            ds.units = (unit,)
    return path


def test_utm_raster_far_from_central_meridian_is_rotated(tmp_path) -> None:
    # UTM 32N's central meridian is 9 E; at 12 E, 60 N the grid is rotated ~2.6 degrees from true north.
    t = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    cx, cy = t.transform(12.0, 60.0)
    x0, y0 = cx - 300.0, cy - 300.0
    slope = 0.2
    path = _ramp_raster(tmp_path / "ramp.tif", 32632, x0, y0, slope)
    res = import_site(
        Box.from_center(60.0, 12.0, 400.0, 400.0), ImportConfig(voxel_m=1.0, top_m=10.0), dem=path
    )
    w = res.world
    clon, clat = column_centres_lonlat(w)
    gx, _ = t.transform(clon, clat)
    expect = 100.0 + slope * (gx - x0)  # the ramp at each column centre's true grid easting
    surf = surface_alt_m(w)
    err = surf - expect
    assert np.abs(err).max() <= 1.0  # one voxel
    # Ignoring convergence (grid easting = local east) would misplace the ramp by ~2.6 degrees:
    n_m = (np.arange(w.shape[0])[:, None] + 0.5) * w.voxel_m
    e_m = (np.arange(w.shape[1])[None, :] + 0.5) * w.voxel_m
    ox, oy = t.transform(w.origin_lla[1], w.origin_lla[0])
    naive = 100.0 + slope * (ox + e_m + 0 * n_m - x0)
    conv = np.degrees(np.arctan2(*np.gradient(gx, axis=(0, 1))))
    assert 2.4 < abs(float(np.median(conv))) < 2.8
    assert np.abs(surf - naive).max() > 3.0  # a naive import would be off by more than 3 voxels here
    assert np.abs(err).mean() < np.abs(surf - naive).mean() / 5


def test_feet_raster_heights_are_converted(tmp_path) -> None:
    # EPSG:2994 (Oregon Lambert, international feet): x, y and, undeclared, z in feet.
    t = Transformer.from_crs("EPSG:4326", "EPSG:2994", always_xy=True)
    cx, cy = t.transform(-123.07, 44.05)
    path = _ramp_raster(tmp_path / "ft.tif", 2994, cx - 600, cy - 600, 0.0, px=2.0)
    res = import_site(
        Box.from_center(44.05, -123.07, 200.0, 200.0), ImportConfig(voxel_m=2.0, top_m=10.0), dem=path
    )
    assert res.sources[0]["z_unit_from"] == "horizontal unit"
    assert res.sources[0]["z_unit_m"] == pytest.approx(0.3048)
    assert np.abs(surface_alt_m(res.world) - 100 * 0.3048).max() <= 1.0 + 1e-9
    # A declared band unit wins over the horizontal one.
    path2 = _ramp_raster(tmp_path / "m.tif", 2994, cx - 600, cy - 600, 0.0, px=2.0, unit="metre")
    res2 = import_site(
        Box.from_center(44.05, -123.07, 200.0, 200.0), ImportConfig(voxel_m=2.0, top_m=10.0), dem=path2
    )
    assert res2.sources[0]["z_unit_from"] == "file"
    assert np.abs(surface_alt_m(res2.world) - 100.0).max() <= 1.0 + 1e-9


def test_bbox_and_center_boxes() -> None:
    b = Box.from_bbox(46.505, -93.921, 46.507, -93.918)
    assert b.origin_lat_deg == 46.505 and b.origin_lon_deg == -93.921
    assert b.size_n_m == pytest.approx(222.4, abs=0.5) and b.size_e_m == pytest.approx(230.0, abs=1.0)
    c = Box.from_center(46.506, -93.9195, 200.0, 300.0)
    lon, lat = c.column_lonlat(100.0)
    assert lon.shape == (2, 3, 1, 1)
    n, e, _ = c.to_ned(np.array([-93.9195]), np.array([46.506]))
    assert n[0] == pytest.approx(100.0, abs=0.01) and e[0] == pytest.approx(
        150.0, abs=0.01
    )  # two tangent planes


def test_height_attribute_parsing() -> None:
    from lfscan_cli.sites.footprints import parse_length_m

    assert parse_length_m(12) == 12.0 and parse_length_m("12.5") == 12.5 and parse_length_m("12 m") == 12.0
    assert parse_length_m("40 ft") == pytest.approx(12.192) and parse_length_m("40'") == pytest.approx(12.192)
    for bad in (None, "", "tall", -3, 0, float("nan"), True, "12 storeys"):
        assert parse_length_m(bad) is None


def test_solid_below_fills_under_obstacles_and_can_be_turned_off() -> None:
    from tests.sites.conftest import geodata

    path = geodata("laspy_autzen_trim.laz")
    box = Box.from_center(44.05073, -123.07119, 150.0, 300.0)
    solid = import_site(box, ImportConfig(voxel_m=2.0), points=[path]).world
    hollow = import_site(box, ImportConfig(voxel_m=2.0, solid_below=False), points=[path]).world
    assert solid.shape == hollow.shape and solid.origin_lla == hollow.origin_lla
    # Same tops (the highest obstacle voxel of a column is occupied either way), more solid below.
    assert np.array_equal(solid.ground_top_vox(), hollow.ground_top_vox())
    assert (solid.occupied | hollow.occupied == solid.occupied).all()
    assert solid.occupied.sum() > hollow.occupied.sum()
    # Hollow columns: a free voxel with an occupied one right above it (under a crown or a roof).
    assert (~hollow.occupied[:, :, :-1] & hollow.occupied[:, :, 1:]).any()
    assert not (~solid.occupied[:, :, :-1] & solid.occupied[:, :, 1:]).any()


def _hole_raster(path, hole_px: int, crs: str | None = "EPSG:32632"):
    t = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    cx, cy = t.transform(9.0, 47.0)
    n = 200
    h = np.full((n, n), 300.0, dtype=np.float32)
    a = n // 2 - hole_px // 2
    h[a : a + hole_px, a : a + hole_px] = -9999.0
    kw = {"crs": crs} if crs else {}
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=n,
        height=n,
        count=1,
        dtype="float32",
        nodata=-9999.0,
        transform=from_origin(cx - n / 2, cy + n / 2, 1.0, 1.0),
        **kw,
    ) as ds:
        ds.write(h, 1)
    return path


def test_nodata_hole_filled_or_refused(tmp_path) -> None:
    from lfscan_cli.sites import SiteError

    box = Box.from_center(47.0, 9.0, 120.0, 120.0)
    small = _hole_raster(tmp_path / "small.tif", 10)
    res = import_site(box, ImportConfig(voxel_m=4.0, top_m=12.0), dem=small)
    assert res.sources[0]["pixels_filled"] == 100
    assert np.abs(surface_alt_m(res.world) - 300.0).max() <= 2.0
    big = _hole_raster(tmp_path / "big.tif", 80)
    with pytest.raises(SiteError, match=r"no height under \d+ of 900 columns"):
        import_site(box, ImportConfig(voxel_m=4.0, top_m=12.0, fill_m=10.0), dem=big)
    # A wider fill reaches the middle of the hole.
    res = import_site(box, ImportConfig(voxel_m=4.0, top_m=12.0, fill_m=60.0), dem=big)
    assert res.sources[0]["pixels_filled"] == 6400


def test_crs_option_only_for_files_without_one(tmp_path) -> None:
    from pyproj import CRS

    from lfscan_cli.sites import SiteError

    box = Box.from_center(47.0, 9.0, 60.0, 60.0)
    bare = _hole_raster(tmp_path / "bare.tif", 0, crs=None)
    with pytest.raises(SiteError, match="--crs"):
        import_site(box, ImportConfig(voxel_m=4.0, top_m=12.0), dem=bare)
    res = import_site(box, ImportConfig(voxel_m=4.0, top_m=12.0), dem=bare, crs_option=CRS.from_epsg(32632))
    assert res.sources[0]["crs_from"] == "--crs" and res.sources[0]["crs"].startswith("EPSG:32632")
    own = _hole_raster(tmp_path / "own.tif", 0)
    res = import_site(box, ImportConfig(voxel_m=4.0, top_m=12.0), dem=own, crs_option=CRS.from_epsg(4326))
    assert res.sources[0]["crs_from"] == "file"
