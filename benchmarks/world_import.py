"""World import speed: voxelising the largest shared point cloud against Open3D, and a 1 km^2 import.

    .venv/bin/python benchmarks/world_import.py [--repeats 7] [--voxel-m 2] [--keep DIR]

Part 1, voxelising (same run, same points, runs alternated, medians): the largest shared cloud
(`laspy_autzen_trim.laz`, 110,000 points) in local metres, into voxels of --voxel-m, by
`lfscan_cli.sites.voxelize.voxelize_points` against Open3D's
`VoxelGrid.create_from_point_cloud` (`pip install open3d`; it also needs libusb-1.0 on Linux). Both
start from the same numpy (P, 3) float64 array; Open3D's time includes the conversion to its
`Vector3dVector` (its input type) and is also shown without it. The voxel sets are compared. The
same is repeated on the cloud tiled 20 times (2.2 M points), to see the scaling.

Part 2, a whole import (`lfscan world import` as a subprocess, so peak memory is the process's own
maximum resident set): 1 km x 1 km at 2 m voxels from a DEM (1 m GeoTIFF, UTM) and a LAZ point cloud
(about 4 points per square metre: ground, trees, buildings). No shared file covers 1 km^2, so both
are generated here (terrain from smooth noise); the import reads them like any other file.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lfscan_cli.sites.voxelize import voxelize_points  # noqa: E402

GEODATA = Path(os.environ.get("LFSCAN_GEODATA", ROOT.parent / "shared" / "real-geodata"))


def local_points(path: Path) -> np.ndarray:
    """(P, 3) metres: the cloud's points in a local tangent plane (pyproj + pymap3d)."""
    import laspy
    import pymap3d
    from pyproj import Transformer

    las = laspy.read(path)
    crs = las.header.parse_crs()
    t = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon, lat = t.transform(np.asarray(las.x), np.asarray(las.y))
    z = np.asarray(las.z) * crs.axis_info[0].unit_conversion_factor
    n, e, d = pymap3d.geodetic2ned(lat, lon, z, float(lat.min()), float(lon.min()), 0.0)
    return np.stack([e, n, -d], axis=1)


def bench_voxelize(xyz: np.ndarray, voxel_m: float, repeats: int) -> dict:
    try:
        import open3d as o3d
    except ImportError as e:
        o3d = None
        why = f"open3d not importable: {e}"
    ours, peer, peer_core = [], [], []
    n_ours = n_peer = None
    same = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        vox = voxelize_points(xyz, voxel_m, origin=xyz.min(axis=0) - voxel_m / 2)
        ours.append(time.perf_counter() - t0)
        n_ours = len(vox)
        if o3d is not None:
            t0 = time.perf_counter()
            pcd = o3d.geometry.PointCloud()
            pcd.points = o3d.utility.Vector3dVector(xyz)
            t1 = time.perf_counter()
            grid = o3d.geometry.VoxelGrid.create_from_point_cloud(pcd, voxel_size=voxel_m)
            t2 = time.perf_counter()
            peer.append(t2 - t0)
            peer_core.append(t2 - t1)
            if same is None:
                got = np.array([v.grid_index for v in grid.get_voxels()], dtype=np.int64)
                n_peer = len(got)
                same = {tuple(r) for r in got.tolist()} == {tuple(r) for r in vox.tolist()}
    out = {
        "points": int(len(xyz)),
        "voxel_m": voxel_m,
        "voxels_lfscan": n_ours,
        "lfscan_s": statistics.median(ours),
    }
    if o3d is None:
        out["open3d"] = why
    else:
        med, core = statistics.median(peer), statistics.median(peer_core)
        out.update(
            voxels_open3d=n_peer,
            same_voxels=same,
            open3d_s=med,
            open3d_core_s=core,
            ratio=med / out["lfscan_s"],
            ratio_core=core / out["lfscan_s"],
        )
    return out


def make_site(
    d: Path, size_m: float = 1000.0, pts_per_m2: float = 4.0, seed: int = 0
) -> tuple[Path, Path, str]:
    """A 1 m DEM GeoTIFF and a LAZ cloud (ground, trees, buildings) over size_m x size_m in UTM 32N."""
    import laspy
    import rasterio
    from pyproj import CRS, Transformer
    from rasterio.transform import from_origin
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    lat, lon = 47.3977, 8.5456
    x0, y0 = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(lon, lat)
    pad = 60.0
    n = int(size_m + 2 * pad)
    terrain = 450.0 + 40.0 * gaussian_filter(rng.standard_normal((n, n)), 60) / 0.01
    terrain = 450.0 + (terrain - terrain.mean()) / max(terrain.std(), 1e-9) * 12.0
    west, north = x0 - size_m / 2 - pad, y0 + size_m / 2 + pad
    dem = d / "dem.tif"
    with rasterio.open(
        dem,
        "w",
        driver="GTiff",
        width=n,
        height=n,
        count=1,
        dtype="float32",
        crs="EPSG:32632",
        transform=from_origin(west, north, 1.0, 1.0),
        compress="deflate",
    ) as ds:
        ds.write(terrain.astype(np.float32), 1)

    def ground_at(x, y):
        c = np.clip((x - west).astype(int), 0, n - 1)
        r = np.clip((north - y).astype(int), 0, n - 1)
        return terrain[r, c]

    total = int(pts_per_m2 * (size_m + 2 * pad) ** 2)
    x = west + rng.random(total) * n
    y = north - rng.random(total) * n
    z = ground_at(x, y).astype(np.float64)
    cls = np.full(total, 2, dtype=np.uint8)
    # Buildings: 150 boxes 10-40 m wide, 6-30 m tall: their points on the roofs.
    for _ in range(150):
        bx, by = west + rng.random() * n, north - rng.random() * n
        w, h = rng.uniform(10, 40, 2)
        top = rng.uniform(6, 30)
        inb = (np.abs(x - bx) < w / 2) & (np.abs(y - by) < h / 2)
        z[inb] = ground_at(np.array([bx]), np.array([by]))[0] + top
        cls[inb] = 6
    # Trees: 3000 crowns of radius 2-5 m, 5-20 m tall.
    tx, ty = west + rng.random(3000) * n, north - rng.random(3000) * n
    from scipy.spatial import cKDTree

    tree = cKDTree(np.stack([tx, ty], axis=1))
    dist, k = tree.query(np.stack([x, y], axis=1))
    rad = rng.uniform(2, 5, 3000)[k]
    ht = rng.uniform(5, 20, 3000)[k]
    intree = (dist < rad) & (cls == 2) & (rng.random(total) < 0.7)
    z[intree] += ht[intree] * (1 - 0.3 * dist[intree] / rad[intree])
    cls[intree] = 5
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets = np.array([west, north - n, 0.0])
    header.scales = np.array([0.01, 0.01, 0.01])
    header.add_crs(CRS.from_epsg(32632))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.classification = cls
    cloud = d / "cloud.laz"
    las.write(str(cloud))
    return dem, cloud, f"{lat},{lon}"


def bench_import(d: Path, repeats: int, voxel_m: float) -> dict:
    if (d / "dem.tif").exists() and (d / "cloud.laz").exists():  # --keep DIR from an earlier run
        dem, cloud, center = d / "dem.tif", d / "cloud.laz", "47.3977,8.5456"
    else:
        dem, cloud, center = make_site(d)
    import laspy

    n_points = laspy.open(str(cloud)).header.point_count
    # VmHWM (peak resident set) is per address space and starts afresh at exec, unlike ru_maxrss,
    # which a child inherits from the (large) benchmark process that forked it.
    code = (
        "import sys, time, json\n"
        "def hwm():\n"
        "    for line in open('/proc/self/status'):\n"
        "        if line.startswith('VmHWM:'):\n"
        "            return int(line.split()[1])\n"
        "from lfscan_cli.cli.main import main\n"
        "base = hwm()\n"
        "t0, c0 = time.perf_counter(), time.process_time()\n"
        "rc = main(sys.argv[1:])\n"
        "dt, dc = time.perf_counter() - t0, time.process_time() - c0\n"
        "sys.stderr.write(json.dumps({'rc': rc, 'wall_s': dt, 'cpu_s': dc, 'base_rss_kb': base,\n"
        "    'peak_rss_kb': hwm()}) + '\\n')\n"
    )
    args = [
        "world",
        "import",
        "--dem",
        str(dem),
        "--points",
        str(cloud),
        "--center",
        center,
        "--size-m",
        "1000,1000",
        "--voxel-m",
        str(voxel_m),
        "-o",
        str(d / "site.npz"),
        "--json",
    ]
    runs = []
    for _ in range(repeats):
        p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT)
        stat = json.loads(p.stderr.strip().splitlines()[-1])
        if stat["rc"] != 0:
            raise SystemExit(f"import failed: {p.stderr}")
        runs.append(stat)
        doc = json.loads(p.stdout)
    walls = [r["wall_s"] for r in runs]
    return {
        "points_in_file": int(n_points),
        "dem_px": "1120 x 1120",
        "size_vox": doc["size_vox"],
        "wall_s_median": statistics.median(walls),
        "wall_s_all": walls,
        "cpu_s_median": statistics.median(r["cpu_s"] for r in runs),
        "peak_rss_mb_max": max(r["peak_rss_kb"] for r in runs) / 1024,
        "rss_before_import_mb": runs[0]["base_rss_kb"] / 1024,
        "obstacle_fraction": doc["obstacle_fraction"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--voxel-m", type=float, default=2.0)
    ap.add_argument("--keep", type=Path, default=None, help="Keep the generated 1 km^2 inputs here.")
    args = ap.parse_args()
    src = GEODATA / "laspy_autzen_trim.laz"
    if not src.exists():
        raise SystemExit(f"{src} not present: part 1 needs the shared geodata")
    xyz = local_points(src)
    print("voxelising", src.name)
    r1 = bench_voxelize(xyz, args.voxel_m, args.repeats)
    print(json.dumps(r1, indent=2))
    rng = np.random.default_rng(0)
    big = np.concatenate(
        [xyz + np.array([i * 400.0, 0, 0]) + rng.normal(0, 0.05, xyz.shape) for i in range(20)]
    )
    print("voxelising the same cloud tiled 20 times")
    r2 = bench_voxelize(big, args.voxel_m, max(3, args.repeats // 2))
    print(json.dumps(r2, indent=2))
    print("whole import: 1 km x 1 km, DEM + LAZ, voxel", args.voxel_m, "m")
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
        r3 = bench_import(args.keep, max(3, args.repeats // 2), args.voxel_m)
    else:
        with tempfile.TemporaryDirectory() as t:
            r3 = bench_import(Path(t), max(3, args.repeats // 2), args.voxel_m)
    print(json.dumps(r3, indent=2))
    print(
        f"\nvoxelise {r1['points']:,} pts: lfscan {r1['lfscan_s'] * 1e3:.1f} ms"
        + (
            f", Open3D {r1['open3d_s'] * 1e3:.1f} ms ({r1['open3d_core_s'] * 1e3:.1f} ms without the conversion), "
            f"ratio {r1['ratio']:.2f}x ({r1['ratio_core']:.2f}x), same voxels: {r1['same_voxels']}"
            if "ratio" in r1
            else ""
        )
    )
    if "ratio" in r2:
        print(
            f"voxelise {r2['points']:,} pts: lfscan {r2['lfscan_s'] * 1e3:.1f} ms, Open3D {r2['open3d_s'] * 1e3:.1f} ms "
            f"({r2['open3d_core_s'] * 1e3:.1f} ms), ratio {r2['ratio']:.2f}x ({r2['ratio_core']:.2f}x), same: {r2['same_voxels']}"
        )
    print(
        f"import 1 km^2 at {args.voxel_m:g} m ({r3['points_in_file']:,} points): median {r3['wall_s_median']:.2f} s wall, "
        f"{r3['cpu_s_median']:.2f} s CPU (all threads), "
        f"peak RSS {r3['peak_rss_mb_max']:.0f} MB ({r3['rss_before_import_mb']:.0f} MB before the import started)"
    )


if __name__ == "__main__":
    main()
