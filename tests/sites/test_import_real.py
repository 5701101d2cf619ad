"""Every shared real file imported, and the world checked against the file read independently.

Independent here means: the file read again with rasterio / laspy / geopandas directly, its
coordinates transformed with a fresh pyproj Transformer into the world's own frame
(World.lla_to_voxel, World.voxel_to_lla), not through lfscan_cli.sites.
"""

from __future__ import annotations

import numpy as np
import pytest
from pyproj import Transformer

from lfscan_cli.sites import Box, ImportConfig, import_site
from tests.sites.conftest import column_centres_lonlat, geodata, surface_alt_m

# (file, box centre lat, lon, size north, east m, voxel m): boxes well inside each raster.
DEMS = [
    ("opengeos-lidar_dem.tif", 46.50604, -93.91951, 300.0, 300.0, 4.0),
    ("fieldimager-ws5_dsm.tif", 44.11881, -89.54170, 70.0, 70.0, 1.0),
    ("pysheds_dem.tif", 32.672, -97.332, 20000.0, 20000.0, 100.0),
]


def _dem_at(path, lon, lat) -> tuple[np.ndarray, np.ndarray]:
    """Raster value (nearest pixel, via rasterio's own sample) at lon/lat, and whether it is valid."""
    import rasterio

    with rasterio.open(path) as ds:
        t = Transformer.from_crs("EPSG:4326", ds.crs.to_wkt(), always_xy=True)
        x, y = t.transform(lon.ravel(), lat.ravel())
        vals = np.array([v[0] for v in ds.sample(zip(x, y, strict=True), masked=True)], dtype=object)
        data = np.array([float(np.ma.getdata(v)) for v in vals])
        ok = np.array([not np.ma.is_masked(v) for v in vals]) & (np.abs(data) < 1e30)
    return data.reshape(lon.shape), ok.reshape(lon.shape)


@pytest.mark.parametrize("name,lat,lon,sn,se,v", DEMS, ids=[d[0] for d in DEMS])
def test_dem_terrain_within_one_voxel_of_the_raster(name, lat, lon, sn, se, v) -> None:
    path = geodata(name)
    res = import_site(Box.from_center(lat, lon, sn, se), ImportConfig(voxel_m=v), dem=path)
    w = res.world
    assert w.shape[:2] == (int(np.ceil(sn / v - 1e-9)), int(np.ceil(se / v - 1e-9)))
    clon, clat = column_centres_lonlat(w)
    pick = np.random.default_rng(0).choice(clon.size, size=min(clon.size, 1500), replace=False)
    dem, ok = _dem_at(path, clon.ravel()[pick], clat.ravel()[pick])
    err = surface_alt_m(w).ravel()[pick] - dem
    assert ok.mean() > 0.8
    # The top of the solid column is the voxel boundary nearest the highest height under the column.
    assert np.abs(err[ok]).max() <= v, f"max |surface - DEM| {np.abs(err[ok]).max():.2f} m"
    assert np.median(np.abs(err[ok])) <= v / 2
    # Every column has terrain, the lowest exactly one voxel; the top leaves --top-m of airspace.
    top = w.ground_top_vox()
    assert top.min() >= 1 and top.min() <= 2
    assert (w.shape[2] - top.max()) * v >= 60.0 - 1e-9
    src = res.sources[0]
    assert src["kind"] == "dem" and src["pixels_read"] > 0 and src["used_for"] == "terrain"
    if name.startswith("fieldimager"):
        assert src["pixels_nodata"] > 0 and src["pixels_filled"] > 0


def test_geographic_dem_is_resampled_to_metres() -> None:
    """pysheds' DEM is in degrees: the grid is metric, 200 x 200 columns of 100 m."""
    path = geodata("pysheds_dem.tif")
    res = import_site(
        Box.from_center(32.672, -97.332, 20000.0, 20000.0), ImportConfig(voxel_m=100.0), dem=path
    )
    assert res.world.shape[:2] == (200, 200)
    assert res.sources[0]["crs"].startswith("EPSG:4326")
    assert 60 < res.sources[0]["pixel_m"] < 100


def _las_local(path, world):
    """Points of a LAS file in the world's voxel indices, read and transformed independently."""
    import laspy

    las = laspy.read(path)
    crs = las.header.parse_crs()
    t = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon, lat = t.transform(np.asarray(las.x), np.asarray(las.y))
    unit = crs.axis_info[0].unit_conversion_factor  # every shared LAS keeps z in its x/y unit
    alt = np.asarray(las.z) * unit
    idx = world.lla_to_voxel(lat, lon, alt)
    inside = (idx[:, 0] >= 0) & (idx[:, 0] < world.shape[0]) & (idx[:, 1] >= 0) & (idx[:, 1] < world.shape[1])
    return idx, inside, np.asarray(las.classification), alt


LAS = [
    # file, centre lat, lon, size n, e, voxel, fill_m
    ("laspy_autzen_trim.laz", 44.05073, -123.07119, 150.0, 300.0, 2.0, 20.0),
    ("laspy_autzen_geo_proj.las", 44.05614, -123.06895, 1200.0, 900.0, 25.0, 2000.0),
    ("laspy_file_with_both_wkt_and_geotiff_vlrs.las", 41.454855, -97.062595, 10.0, 16.0, 1.0, 5.0),
    ("lidR_Topography.laz", 47.60892, -70.91633, 260.0, 260.0, 4.0, 40.0),  # sparse ground under forest
]


@pytest.mark.parametrize("name,lat,lon,sn,se,v,fill", LAS, ids=[x[0] for x in LAS])
def test_point_cloud_counts_terrain_and_obstacles(name, lat, lon, sn, se, v, fill) -> None:
    path = geodata(name)
    res = import_site(
        Box.from_center(lat, lon, sn, se),
        ImportConfig(voxel_m=v, fill_m=fill, min_points_per_voxel=2),
        points=[path],
    )
    w = res.world
    idx, inside, cls, alt = _las_local(path, w)
    src = res.sources[0]
    # Point count in the summary = what laspy reads inside the box.
    assert src["points_in_box"] == int(inside.sum())
    counts = dict(zip(*np.unique(cls[inside], return_counts=True), strict=True))
    assert src["classes_in_box"] == {str(int(k)): int(c) for k, c in counts.items()}
    # Terrain: the solid top of columns holding ground points is within one voxel of their highest one.
    g = inside & np.isin(cls, [2, 9, 11])  # ground, water, road surface
    top = np.full(w.shape[:2], -np.inf)
    np.maximum.at(top, (idx[g, 0], idx[g, 1]), alt[g])
    allp = np.full(w.shape[:2], -np.inf)
    keep = inside & ~np.isin(cls, [7, 18])
    np.maximum.at(allp, (idx[keep, 0], idx[keep, 1]), alt[keep])
    has = np.isfinite(top)
    bare = has & (allp <= top + 0.5)  # nothing stands on these columns
    surf = surface_alt_m(w)
    assert bare.sum() >= 20  # forest (lidR) has few bare columns, Autzen many
    assert np.abs(surf[bare] - top[bare]).max() <= v + 1e-6
    assert (surf[has] >= top[has] - v - 1e-6).all()  # obstacles only ever raise a column
    # Obstacles: voxels with >= 2 points of a building or vegetation class well above ground are occupied.
    obst = inside & ~np.isin(cls, [2, 7, 9, 11, 18]) & (idx[:, 2] >= 0) & (idx[:, 2] < w.shape[2])
    key, n = np.unique(idx[obst], axis=0, return_counts=True)
    ground_here = top[key[:, 0], key[:, 1]]
    sel = (n >= 2) & np.isfinite(ground_here)
    sel[sel] &= (w.origin_lla[2] + key[sel, 2] * v - ground_here[sel]) > 2 * v
    if name != "laspy_autzen_geo_proj.las":  # 106 points over a square km: no voxel holds two
        assert sel.sum() > 10
    assert w.occupied[key[sel, 0], key[sel, 1], key[sel, 2]].all()


def test_building_points_make_building_voxels() -> None:
    """Nebraska tile: the columns of class-6 (building) points are solid up to the roof."""
    path = geodata("laspy_file_with_both_wkt_and_geotiff_vlrs.las")
    res = import_site(
        Box.from_center(41.454855, -97.062595, 10.0, 16.0),
        ImportConfig(voxel_m=1.0, fill_m=5.0),
        points=[path],
    )
    w = res.world
    idx, inside, cls, alt = _las_local(path, w)
    b = inside & (cls == 6)
    assert b.sum() > 1500
    roof = np.full(w.shape[:2], -np.inf)
    np.maximum.at(roof, (idx[b, 0], idx[b, 1]), alt[b])
    cols = np.isfinite(roof)
    surf = surface_alt_m(w)
    # Columns of building points reach (within a voxel) the highest building point above them.
    assert np.quantile(surf[cols] - roof[cols], 0.05) >= -1.0
    # Heights in US survey feet were converted: the ground is at ~413 m (1354 ftUS), the roof ~4.4 m
    # above it (14.5 ft), and the world's columns say the same.
    g = inside & (cls == 2)
    assert 405 < np.median(alt[g]) < 420 and 2 < np.median(alt[b]) - np.median(alt[g]) < 10
    assert 405 < np.median(surface_alt_m(w)) < 425
    assert res.sources[0]["z_unit_from"] == "file"
    assert res.sources[0]["z_unit_m"] == pytest.approx(1200 / 3937)
    assert res.stats["points_noise"] == int((inside & (cls == 7)).sum())


def test_two_clouds_of_one_site() -> None:
    """Autzen's 110k-point LAZ (custom WKT, feet) and its 106-point LAS (EPSG:2994) together."""
    a = geodata("laspy_autzen_trim.laz")
    b = geodata("laspy_autzen_geo_proj.las")
    box = Box.from_center(44.05073, -123.07119, 400.0, 500.0)
    res = import_site(box, ImportConfig(voxel_m=4.0, fill_m=300.0), points=[a, b])
    ins = [s["points_in_box"] for s in res.sources]
    assert ins[0] == 110_000 and 0 < ins[1] < 106
    assert res.stats["points_in_box"] == sum(ins)


def _footprint_columns(path, world, crs=None):
    """Per footprint: the world columns whose centre lies inside it (shapely, independent transform)."""
    import geopandas as gpd
    import shapely

    gdf = gpd.read_file(path)
    if gdf.crs is None:
        gdf = gdf.set_crs(crs)
    gdf = gdf.to_crs("EPSG:4326")
    clon, clat = column_centres_lonlat(world)
    pts = shapely.points(clon.ravel(), clat.ravel())
    tree = shapely.STRtree(pts)
    out = []
    for geom, h in zip(gdf.geometry, gdf.get("height", [None] * len(gdf)), strict=True):
        hit = tree.query(geom, predicate="contains")
        if len(hit):
            out.append((np.unravel_index(hit, clon.shape), h))
    return out


def test_manhattan_footprints_extruded_by_height() -> None:
    path = geodata("poly-extrude_buildings-ny.geojson")
    ground = 10.0
    res = import_site(
        Box.from_center(40.7100, -74.0085, 800.0, 800.0),
        ImportConfig(voxel_m=4.0, flat_ground_m=ground),
        buildings=[path],
    )
    w = res.world
    surf = surface_alt_m(w)
    cols = _footprint_columns(path, w)
    assert len(cols) > 500
    checked = 0
    for (ii, jj), h in cols:
        # Each footprint column is at least as high as that building (a taller overlap may win).
        assert (surf[ii, jj] >= ground + float(h) - w.voxel_m).all()
        checked += len(ii)
    covered = np.zeros(w.shape[:2], bool)
    for (ii, jj), _ in cols:
        covered[ii, jj] = True
    # Columns touching no footprint are plain ground (one voxel of slack for touched edges).
    from scipy import ndimage

    near = ndimage.binary_dilation(covered, iterations=1)
    assert (np.abs(surf[~near] - ground) <= w.voxel_m).mean() > 0.9
    assert res.sources[0]["height_from"] == {"height": res.sources[0]["footprints_in_box"]}
    # The tallest column is the tallest footprint in the box (One World Trade Center's 541 m spire).
    assert abs(surf.max() - ground - res.sources[0]["height_range_m"][1]) <= w.voxel_m
    assert checked > 5000


def test_dc_shapefile_crs_from_prj_and_default_height() -> None:
    path = geodata("osgearth_dcbuildings.shp")
    res = import_site(
        Box.from_center(38.8989, -77.0369, 600.0, 600.0),
        ImportConfig(voxel_m=4.0, flat_ground_m=20.0, default_building_height_m=18.0),
        buildings=[path],
    )
    w = res.world
    src = res.sources[0]
    assert "Maryland" in src["crs"] and src["crs_from"] == "file"
    assert src["height_from"] == {"default": src["footprints_in_box"]}
    surf = surface_alt_m(w)
    cols = _footprint_columns(path, w)
    assert len(cols) > 100
    for (ii, jj), _ in cols:
        assert (surf[ii, jj] >= 20.0 + 18.0 - w.voxel_m).all()


def test_dem_with_points_and_buildings_of_one_site(tmp_path) -> None:
    """A DEM written from Autzen's ground class (feet, like the cloud) + the cloud + a footprint."""
    import json

    import laspy
    import rasterio
    from rasterio.transform import from_origin
    from scipy.interpolate import griddata

    path = geodata("laspy_autzen_trim.laz")
    las = laspy.read(path)
    g = np.asarray(las.classification) == 2
    x, y, z = np.asarray(las.x)[g], np.asarray(las.y)[g], np.asarray(las.z)[g]
    res_ft = 10.0
    gx = np.arange(x.min(), x.max(), res_ft)
    gy = np.arange(y.max(), y.min(), -res_ft)
    xx, yy = np.meshgrid(gx + res_ft / 2, gy - res_ft / 2)
    zz = griddata((x, y), z, (xx, yy), method="nearest").astype(np.float32)
    dem = tmp_path / "autzen_dem_ft.tif"
    with rasterio.open(
        dem,
        "w",
        driver="GTiff",
        width=len(gx),
        height=len(gy),
        count=1,
        dtype="float32",
        crs=rasterio.crs.CRS.from_wkt(las.header.parse_crs().to_wkt()),
        transform=from_origin(gx[0], gy[0], res_ft, res_ft),
    ) as ds:
        ds.write(zz, 1)
    lat, lon = 44.05073, -123.07119
    fp = tmp_path / "fp.geojson"
    d = 0.0002
    ring = [
        [lon - d, lat - d],
        [lon + d, lat - d],
        [lon + d, lat + d],
        [lon - d, lat + d],
        [lon - d, lat - d],
    ]
    fp.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"building:levels": 5},
                        "geometry": {"type": "Polygon", "coordinates": [ring]},
                    }
                ],
            }
        )
    )
    res = import_site(
        Box.from_center(lat, lon, 150.0, 300.0),
        ImportConfig(voxel_m=2.0),
        dem=dem,
        points=[path],
        buildings=[fp],
    )
    w = res.world
    assert [s["kind"] for s in res.sources] == ["dem", "points", "footprints"]
    assert res.sources[0]["z_unit_m"] == pytest.approx(0.3048)
    assert res.sources[2]["height_from"] == {"building:levels": 1}
    assert res.ground_from == "dem"
    c = w.lla_to_voxel(lat, lon, w.origin_lla[2])
    top = surface_alt_m(w)[c[0], c[1]]
    dem_here, _ = _dem_at(dem, np.array([lon]), np.array([lat]))
    assert top >= dem_here[0] * 0.3048 + 15.0 - 2 * w.voxel_m
