"""`lfscan export RUN`: every file read back with laspy, geopandas and trimesh, and checked against the run."""

from __future__ import annotations

import io

import numpy as np
import pytest

from lfscan_cli.sites import Box, ImportConfig, import_site
from tests.sites.conftest import geodata


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder whose coverage.npz has the flight's layout, on a world imported from the Minnesota DEM.

    The measured voxels and the tracks are drawn here (a flight takes minutes); the keys, dtypes and
    frames are those `lfscan fly` writes (flight/mission.py `_write_coverage`).
    """
    dem = geodata("opengeos-lidar_dem.tif")
    w = import_site(
        Box.from_center(46.50604, -93.91951, 120.0, 160.0), ImportConfig(voxel_m=4.0, top_m=24.0), dem=dem
    ).world
    rng = np.random.default_rng(1)
    free = np.argwhere(~w.occupied)
    pick = free[rng.choice(len(free), size=300, replace=False)]
    measured = np.zeros(w.shape, bool)
    measured[pick[:, 0], pick[:, 1], pick[:, 2]] = True
    t = np.linspace(0, 60, 121)
    tracks = {}
    for role, de in (("leader", 0.0), ("follower", 8.0)):
        n = 10 + 80 * t / 60
        e = 20 + de + 30 * np.sin(t / 10)
        d = -np.full_like(t, (w.ground_top_vox().max() + 2) * w.voxel_m)
        lat, lon, alt = __import__("pymap3d").ned2geodetic(n, e, d, *w.origin_lla)
        tracks[f"{role}_lla"] = np.stack([lat, lon, alt], axis=1)
        tracks[f"{role}_t_unix_s"] = 1.766e9 + t
    d = tmp_path_factory.mktemp("run")
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        measured=measured,
        occupied=w.occupied,
        voxel_m=np.float64(w.voxel_m),
        origin_lla=np.asarray(w.origin_lla),
        coverage=np.float64(measured.sum() / (~w.occupied).sum()),
        **tracks,
    )
    (d / "coverage.npz").write_bytes(buf.getvalue())
    return d, w, measured, tracks


def test_export_files_open_back(run_cli, run_dir) -> None:
    import geopandas as gpd
    import laspy
    import trimesh
    from pyproj import CRS, Transformer

    d, w, measured, tracks = run_dir
    r = run_cli("export", str(d), "--json")
    assert r.code == 0, r.err
    man = r.json()
    out = d / "export"
    # LAS: georeferenced (UTM 15N here), one point per measured voxel + obstacle surface voxels.
    las = laspy.read(out / "voxels.las")
    crs = las.header.parse_crs()
    assert crs is not None and crs.to_epsg() == 32615
    cls = np.asarray(las.classification)
    assert int((cls == 64).sum()) == int(measured.sum()) == man["las"]["measured"]
    assert int((cls == 65).sum()) == man["las"]["obstacle"] > 0
    assert np.array_equal(np.asarray(las.measured) == 1, cls == 64)
    t = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon, lat = t.transform(np.asarray(las.x), np.asarray(las.y))
    idx = w.lla_to_voxel(lat, lon, np.asarray(las.z))
    got = {tuple(v) for v in idx[cls == 64].tolist()}
    assert got == {tuple(v) for v in np.argwhere(measured).tolist()}
    assert w.occupied[tuple(idx[cls == 65].T)].all()
    # GeoJSON and KML: both tracks (lon, lat, alt) and the mission box.
    for name in ("tracks.geojson", "tracks.kml"):
        g = gpd.read_file(out / name)
        assert CRS(g.crs).to_epsg() == 4326
        names = sorted(g["name"] if "name" in g else g["Name"])
        assert names == ["follower track", "leader track", "mission box"]
        lines = g[g.geometry.geom_type == "LineString"]
        for _, row in lines.iterrows():
            role = (row["name"] if "name" in g else row["Name"]).split()[0]
            xyz = np.asarray(row.geometry.coords)
            ref = tracks[f"{role}_lla"]
            assert np.allclose(xyz[:, 0], ref[:, 1], atol=1e-7) and np.allclose(
                xyz[:, 1], ref[:, 0], atol=1e-7
            )
            assert np.allclose(xyz[:, 2], ref[:, 2], atol=1e-3)
        box = g[g.geometry.geom_type == "Polygon"].geometry.iloc[0]
        assert box.contains(
            __import__("shapely").Point(tracks["leader_lla"][5, 1], tracks["leader_lla"][5, 0])
        )
    assert "<altitudeMode>absolute</altitudeMode>" in (out / "tracks.kml").read_text()
    # Mesh: closed, in the same UTM CRS, spanning the grid's footprint and from bottom to terrain top.
    mesh = trimesh.load(out / "world_surface.ply", force="mesh")
    # (Not 'watertight' in trimesh's sense: columns touching along an edge only share it among 4 faces;
    # closed and outward-facing all the same, which the signed volume below checks.)
    assert len(mesh.faces) == man["mesh"]["faces"]
    lo, hi = mesh.bounds
    assert lo[2] == pytest.approx(w.origin_lla[2], abs=0.05)
    assert hi[2] == pytest.approx(w.origin_lla[2] + w.ground_top_vox().max() * w.voxel_m, abs=0.1)
    assert hi[0] - lo[0] == pytest.approx(w.shape[1] * w.voxel_m, rel=0.01)
    # Its enclosed volume is the occupied volume (UTM's scale factor 0.9996 makes it 0.3 % smaller).
    assert mesh.volume == pytest.approx(w.occupied.sum() * w.voxel_m**3, rel=0.01)


def test_tracks_leave_out_samples_before_the_gps_fix(run_cli, run_dir, tmp_path) -> None:
    """Real ArduPilot reports lat = lon = 0 until its GPS has a fix: those samples are no track."""
    import geopandas as gpd

    d, w, _, tracks = run_dir
    with np.load(d / "coverage.npz") as z:
        members = {k: z[k] for k in z.files}
    for role in ("leader", "follower"):
        members[f"{role}_lla"] = np.concatenate([np.zeros((5, 3)), members[f"{role}_lla"]])
    run = tmp_path / "run"
    run.mkdir()
    np.savez(run / "coverage.npz", **members)
    assert run_cli("export", str(run)).code == 0
    g = gpd.read_file(run / "export" / "tracks.geojson")
    lead = g[g["name"] == "leader track"].geometry.iloc[0]
    assert len(lead.coords) == len(tracks["leader_lla"])
    assert min(c[1] for c in lead.coords) > 46


def test_export_obj_and_bad_run(run_cli, run_dir, tmp_path) -> None:
    import trimesh

    d, w, _, _ = run_dir
    r = run_cli("export", str(d), "-o", str(tmp_path / "e"), "--mesh", "obj")
    assert r.code == 0, r.err
    m = trimesh.load(tmp_path / "e" / "world_surface.obj", force="mesh")
    assert m.volume == pytest.approx(w.occupied.sum() * w.voxel_m**3, rel=0.01)
    bad = run_cli("export", str(tmp_path / "nothing-here"))
    assert bad.code == 1 and "no coverage.npz" in bad.err and bad.err.count("\n") == 1
