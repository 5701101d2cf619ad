"""`lfscan world import`: the JSON is `world info --json` plus sources; bad input is one line, exit 1, no file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from tests.sites.conftest import geodata

MN = ["--center", "46.50604,-93.91951", "--size-m", "200,240"]


def test_json_is_world_info_plus_sources(run_cli, tmp_path) -> None:
    dem = geodata("opengeos-lidar_dem.tif")
    out = tmp_path / "site.npz"
    r = run_cli(
        "world", "import", "--dem", str(dem), *MN, "--voxel-m", "4", "--top-m", "40", "-o", str(out), "--json"
    )
    assert r.code == 0, r.err
    doc = r.json()
    info = run_cli("world", "info", str(out), "--json").json()
    sources = doc.pop("sources")
    assert doc == info
    assert doc["size_vox"][:2] == [50, 60] and doc["voxel_m"] == 4.0
    (s,) = sources
    assert s["kind"] == "dem" and s["path"] == str(dem) and s["crs"].startswith("EPSG:26915")
    assert s["pixels_read"] > 200 * 240 and len(s["bounds_lonlat"]) == 4
    png = tmp_path / "h.png"
    assert run_cli("world", "info", str(out), "--png", str(png)).code == 0 and png.stat().st_size > 1000


def test_table_output(run_cli, tmp_path) -> None:
    dem = geodata("opengeos-lidar_dem.tif")
    r = run_cli("world", "import", "--dem", str(dem), *MN, "-o", str(tmp_path / "s.npz"))
    assert r.code == 0, r.err
    assert "sources" in r.out and "terrain" in r.out


def _rgb(path):
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=50,
        height=50,
        count=3,
        dtype="uint8",
        crs="EPSG:26915",
        transform=from_origin(429300, 5150800, 1, 1),
    ) as ds:
        ds.write(np.zeros((3, 50, 50), dtype=np.uint8))
    return path


def _local_crs_raster(path):
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=50,
        height=50,
        count=1,
        dtype="float32",
        crs=rasterio.crs.CRS.from_wkt('LOCAL_CS["site grid",UNIT["metre",1],AXIS["X",EAST],AXIS["Y",NORTH]]'),
        transform=from_origin(0, 50, 1, 1),
    ) as ds:
        ds.write(np.zeros((1, 50, 50), dtype=np.float32))
    return path


def _no_crs_raster(path):
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=50,
        height=50,
        count=1,
        dtype="float32",
        transform=from_origin(0, 50, 1, 1),
    ) as ds:
        ds.write(np.zeros((1, 50, 50), dtype=np.float32))
    return path


BAD = {
    "three bands": (lambda t: ["--dem", str(_rgb(t / "rgb.tif"))], "3 bands"),
    "text as DEM": (lambda t: ["--dem", str(_write(t / "dem.tif", "not a raster\n"))], "not a raster"),
    "box outside the DEM": (
        lambda t: [
            "--dem",
            str(geodata("opengeos-lidar_dem.tif")),
            "--center",
            "47.0,-93.0",
            "--size-m",
            "100,100",
        ],
        "outside",
    ),
    "no points in the box": (
        lambda t: [
            "--dem",
            str(geodata("opengeos-lidar_dem.tif")),
            "--points",
            str(geodata("lidR_Topography.laz")),
        ],
        "no points in the box",
    ),
    "footprints without geometry": (
        lambda t: [
            "--ground-alt-m",
            "0",
            "--buildings",
            str(
                _write(
                    t / "b.geojson",
                    json.dumps(
                        {
                            "type": "FeatureCollection",
                            "features": [{"type": "Feature", "properties": {"height": 9}, "geometry": None}],
                        }
                    ),
                )
            ),
        ],
        "no geometry",
    ),
    "CRS with no way to WGS 84": (
        lambda t: ["--dem", str(_local_crs_raster(t / "local.tif"))],
        "cannot transform",
    ),
    "no CRS and no --crs": (lambda t: ["--dem", str(_no_crs_raster(t / "nocrs.tif"))], "--crs"),
    "zero voxel": (
        lambda t: ["--dem", str(geodata("opengeos-lidar_dem.tif")), "--voxel-m", "0"],
        "--voxel-m",
    ),
    "negative voxel": (
        lambda t: ["--dem", str(geodata("opengeos-lidar_dem.tif")), "--voxel-m", "-2"],
        "--voxel-m",
    ),
    "over the voxel cap": (
        lambda t: ["--dem", str(geodata("opengeos-lidar_dem.tif")), "--max-voxels", "10000"],
        "at least 50 x 60 x 16",
    ),
    "over the voxel cap, exact size": (
        lambda t: ["--dem", str(geodata("opengeos-lidar_dem.tif")), "--max-voxels", "60000"],
        "the grid would be 50 x 60 x",
    ),
    "too little airspace": (
        lambda t: (
            ["--dem", str(geodata("opengeos-lidar_dem.tif")), "--center", "46.50604,-93.91951"]
            + ["--size-m", "20,20", "--voxel-m", "4", "--top-m", "1"]
        ),
        "raise --top-m",
    ),
    "bad --crs": (lambda t: ["--dem", str(_no_crs_raster(t / "n.tif")), "--crs", "EPSG:999999"], "--crs"),
    "no terrain source": (
        lambda t: ["--buildings", str(geodata("osgearth_dcbuildings.shp"))],
        "--ground-alt-m",
    ),
    "bad bbox": (lambda t: ["--ground-alt-m", "0", "--bbox", "46.6,-93.9,46.5,-93.8"], "south"),
}


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_one_line_exit_1_nothing_written(run_cli, tmp_path, case) -> None:
    make, needle = BAD[case]
    args = make(tmp_path)
    if "--center" not in args and "--bbox" not in args:
        args += MN
    out = tmp_path / "site.npz"
    r = run_cli("world", "import", *args, "-o", str(out))
    assert r.code == 1, (r.out, r.err)
    assert r.err.startswith("lfscan: error: ") and r.err.count("\n") == 1, r.err
    assert needle in r.err, r.err
    assert "Traceback" not in r.err
    assert not out.exists()
    assert not list(tmp_path.glob(".site.npz*"))
