"""A flight's results out to GIS and point-cloud tools: LAS voxels, GeoJSON/KML tracks, a surface mesh.

Inputs: a flight run folder's `coverage.npz` (measured and occupied grids, voxel edge, origin, both
tracks in WGS 84). Outputs, in one folder:

- `voxels.las`: one point per measured voxel centre (classification 64) and per obstacle voxel with
  a free face (classification 65; ASPRS user-definable classes), plus an extra dimension `measured`
  (1/0). LAS 1.4, point format 6, x/y in WGS 84 / UTM of the origin's zone, z altitude (metres), the
  CRS as a WKT VLR in the header.
- `tracks.geojson`: the leader's and follower's tracks (LineString, lon/lat/alt) and the mission box
  (Polygon of the grid's outline, bottom and top altitude as properties). RFC 7946 lon/lat.
- `tracks.kml`: the same for Google Earth, altitudes absolute.
- `world_surface.ply`: the faces between occupied voxels and free space (or the grid's outside),
  a closed triangle mesh in the same UTM CRS as the LAS (x easting, y northing, z altitude).
- `export.json`: what was written, counts and CRS.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.sites.errors import SiteError
from lfscan_cli.world.grid import World

CLASS_MEASURED = 64
"""LAS classification of a measured (free, scanned) voxel."""
CLASS_OBSTACLE = 65
"""LAS classification of an occupied voxel with a free face."""


@dataclass
class RunData:
    """What an export needs from a run folder."""

    world: World
    """The world flown in."""
    measured: np.ndarray
    """(X, Y, Z) bool: voxels measured by the beam."""
    tracks_lla: dict[str, np.ndarray]
    """role -> (T, 3) lat_deg, lon_deg, alt_m of each telemetry sample."""


def load_run(run: Path) -> RunData:
    """Read `RUN/coverage.npz` (or that file itself); a missing or malformed one is a SiteError."""
    run = Path(run)
    f = run / "coverage.npz" if run.is_dir() else run
    if not f.exists():
        raise SiteError(f"{run} has no coverage.npz (is it a flight run folder?)")
    try:
        with np.load(f, allow_pickle=False) as z:
            need = ("measured", "occupied", "voxel_m", "origin_lla")
            missing = [k for k in need if k not in z.files]
            if missing:
                raise SiteError(f"{f} lacks {', '.join(missing)}")
            occ = z["occupied"].astype(bool)
            measured = z["measured"].astype(bool)
            world = World(
                occupied=occ, voxel_m=float(z["voxel_m"]), origin_lla=tuple(z["origin_lla"].tolist())
            )
            tracks = {
                r: _with_fix(np.asarray(z[f"{r}_lla"], dtype=np.float64))
                for r in ("leader", "follower")
                if f"{r}_lla" in z.files
            }
    except SiteError:
        raise
    except Exception as e:  # noqa: BLE001 - any unreadable npz is one user-facing line
        raise SiteError(f"{f} is not a readable coverage file: {' '.join(str(e).split())}") from None
    if measured.shape != occ.shape:
        raise SiteError(f"{f}: measured {measured.shape} and occupied {occ.shape} differ in shape")
    return RunData(world=world, measured=measured, tracks_lla=tracks)


def _with_fix(lla: np.ndarray) -> np.ndarray:
    """Track samples that have a position: ArduPilot reports lat = lon = 0 until its GPS has a fix."""
    if lla.ndim != 2 or lla.shape[1] != 3:
        raise SiteError(f"a track must be (T, 3) lat, lon, alt, got shape {lla.shape}")
    ok = np.isfinite(lla).all(axis=1) & ~((lla[:, 0] == 0.0) & (lla[:, 1] == 0.0))
    return lla[ok]


def utm_crs(lat_deg: float, lon_deg: float):
    """The WGS 84 / UTM zone CRS (EPSG 326xx north, 327xx south) containing a point."""
    from pyproj import CRS

    zone = min(60, max(1, int((lon_deg + 180.0) // 6.0) + 1))
    return CRS.from_epsg((32600 if lat_deg >= 0 else 32700) + zone)


def _to_utm(world: World, crs, lat, lon):
    from pyproj import Transformer

    t = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    x, y = t.transform(np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64))
    return np.asarray(x), np.asarray(y)


def surface_voxels(occupied: np.ndarray) -> np.ndarray:
    """Bool mask: occupied voxels with at least one free 6-neighbour (outside the grid counts as free)."""
    pad = np.pad(occupied, 1, constant_values=False)
    inner = pad[1:-1, 1:-1, 1:-1]
    exposed = np.zeros_like(occupied)
    for axis in range(3):
        for shift in (1, -1):
            exposed |= inner & ~np.roll(pad, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return exposed


def write_las(data: RunData, path: Path, crs) -> dict:
    """Measured and obstacle-surface voxel centres as a georeferenced LAS 1.4 file."""
    import laspy

    w = data.world
    meas = np.argwhere(data.measured)
    obst = np.argwhere(surface_voxels(w.occupied))
    idx = np.concatenate([meas, obst]).astype(np.int64)
    cls = np.concatenate([np.full(len(meas), CLASS_MEASURED), np.full(len(obst), CLASS_OBSTACLE)]).astype(
        np.uint8
    )
    lat, lon, alt = w.voxel_to_lla(idx) if len(idx) else (np.zeros(0), np.zeros(0), np.zeros(0))
    x, y = _to_utm(w, crs, lat, lon)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dim(
        laspy.ExtraBytesParams(name="measured", type=np.uint8, description="1 measured voxel")
    )
    lo = np.array([x.min(), y.min(), np.min(alt)]) if len(idx) else np.zeros(3)
    header.offsets = np.floor(lo)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.add_crs(crs)
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, np.asarray(alt)
    las.classification = cls
    las.measured = (cls == CLASS_MEASURED).astype(np.uint8)
    _atomic(path, lambda tmp: las.write(str(tmp)))
    return {"points": int(len(idx)), "measured": int(len(meas)), "obstacle": int(len(obst))}


def mission_box_lonlat(world: World) -> tuple[list[tuple[float, float]], float, float]:
    """The grid's outline (SW, SE, NE, NW, SW) in lon/lat, its bottom and top altitude (metres)."""
    import pymap3d

    x, y, z = world.shape
    v = world.voxel_m
    n = np.array([0, 0, x, x, 0]) * v
    e = np.array([0, y, y, 0, 0]) * v
    lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *world.origin_lla)
    return (
        [(float(a), float(b)) for a, b in zip(lon, lat, strict=True)],
        float(world.origin_lla[2]),
        float(world.origin_lla[2] + z * v),
    )


def _tracks_frame(data: RunData):
    import geopandas as gpd
    import shapely

    ring, bottom, top = mission_box_lonlat(data.world)
    rows, geoms = [], []
    for role, lla in data.tracks_lla.items():
        if len(lla) < 2:
            continue
        geoms.append(shapely.LineString(np.stack([lla[:, 1], lla[:, 0], lla[:, 2]], axis=1)))
        rows.append(
            {
                "name": f"{role} track",
                "kind": "track",
                "role": role,
                "samples": int(len(lla)),
                "alt_min_m": float(lla[:, 2].min()),
                "alt_max_m": float(lla[:, 2].max()),
            }
        )
    geoms.append(shapely.Polygon([(lo, la, top) for lo, la in ring]))
    rows.append(
        {
            "name": "mission box",
            "kind": "mission_box",
            "role": "",
            "samples": 0,
            "alt_min_m": bottom,
            "alt_max_m": top,
        }
    )
    return gpd.GeoDataFrame(rows, geometry=geoms, crs="EPSG:4326")


def write_tracks(data: RunData, geojson: Path, kml: Path) -> dict:
    """Tracks and mission box as GeoJSON (RFC 7946) and KML (absolute altitudes)."""
    gdf = _tracks_frame(data)
    _atomic(geojson, lambda tmp: gdf.to_file(tmp, driver="GeoJSON"))
    k = gdf.copy()
    k["altitudeMode"] = "absolute"
    k["description"] = [
        f"{r['kind']}, altitude {r['alt_min_m']:.1f}..{r['alt_max_m']:.1f} m" for _, r in gdf.iterrows()
    ]
    _atomic(
        kml, lambda tmp: k[["name", "description", "altitudeMode", "geometry"]].to_file(tmp, driver="LIBKML")
    )
    return {"features": int(len(gdf)), "tracks": int((gdf["kind"] == "track").sum())}


def surface_mesh(world: World, crs=None):
    """trimesh.Trimesh of the faces between occupied voxels and free space or the grid's outside.

    Vertices in local ENU metres (x east, y north, z up from the origin), or with `crs` in that
    projected CRS (x easting, y northing, z altitude) via pymap3d and pyproj.
    """
    import trimesh

    occ = world.occupied
    pad = np.pad(occ, 1, constant_values=False)
    v = world.voxel_m
    quads = []
    # For each axis and side: faces of occupied voxels whose neighbour that way is free.
    for axis in range(3):
        for side in (0, 1):
            nb = np.roll(pad, -1 if side else 1, axis=axis)[1:-1, 1:-1, 1:-1]
            cells = np.argwhere(occ & ~nb)
            if not len(cells):
                continue
            corner = cells.astype(np.float64)
            corner[:, axis] += side
            a, b = [i for i in range(3) if i != axis]
            da = np.zeros(3)
            db = np.zeros(3)
            da[a] = 1
            db[b] = 1
            q = np.stack([corner, corner + da, corner + da + db, corner + db], axis=1)
            if side == 0:
                q = q[:, ::-1]  # outward normals
            quads.append(q)
    if not quads:
        raise SiteError("the world has no occupied voxel: no surface to export")
    q = np.concatenate(quads)  # (F, 4, 3) in voxel units (n, e, u)
    verts = q.reshape(-1, 3) * v
    faces = np.arange(len(verts)).reshape(-1, 4)
    tris = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])
    # Local (n, e, u) -> ENU x=e, y=n, z=u (swapping two axes mirrors, so the winding flips: the
    # quads above are ordered for the mirrored frame, and come out facing outward in ENU).
    enu = np.stack([verts[:, 1], verts[:, 0], verts[:, 2]], axis=1)
    mesh = trimesh.Trimesh(vertices=enu, faces=tris, process=True)
    if crs is not None:
        import pymap3d

        lat, lon, alt = pymap3d.enu2geodetic(
            mesh.vertices[:, 0], mesh.vertices[:, 1], mesh.vertices[:, 2], *world.origin_lla
        )
        x, y = _to_utm(world, crs, lat, lon)
        mesh = trimesh.Trimesh(
            vertices=np.stack([x, y, np.asarray(alt)], axis=1), faces=mesh.faces, process=False
        )
    return mesh


def write_mesh(world: World, path: Path, crs) -> dict:
    """The world's surface mesh as PLY (binary) or OBJ, by the file's extension."""
    mesh = surface_mesh(world, crs)
    kind = path.suffix.lower().lstrip(".")
    if kind not in ("ply", "obj"):
        raise SiteError(f"mesh file {path}: use .ply or .obj")
    _atomic(path, lambda tmp: mesh.export(str(tmp), file_type=kind))
    return {
        "vertices": int(len(mesh.vertices)),
        "faces": int(len(mesh.faces)),
        "volume_m3": float(mesh.volume),
    }


def export_run(run: Path, out_dir: Path, *, mesh_format: str = "ply") -> dict:
    """Write voxels.las, tracks.geojson, tracks.kml, world_surface.(ply|obj) and export.json to out_dir."""
    data = load_run(run)
    if mesh_format not in ("ply", "obj"):
        raise SiteError(f"--mesh must be ply or obj, got {mesh_format!r}")
    if out_dir.exists() and not out_dir.is_dir():
        raise SiteError(f"--out {out_dir} is a file; give a folder")
    lat0, lon0, _ = data.world.origin_lla
    crs = utm_crs(lat0, lon0)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "las": out_dir / "voxels.las",
        "geojson": out_dir / "tracks.geojson",
        "kml": out_dir / "tracks.kml",
        "mesh": out_dir / f"world_surface.{mesh_format}",
    }
    manifest = {
        "run": str(run),
        "out_dir": str(out_dir),
        "crs": f"EPSG:{crs.to_epsg()} {crs.name}",
        "origin_lla": list(data.world.origin_lla),
        "las": {
            "path": str(files["las"]),
            **write_las(data, files["las"], crs),
            "classes": {str(CLASS_MEASURED): "measured", str(CLASS_OBSTACLE): "obstacle"},
        },
        "tracks": {
            "geojson": str(files["geojson"]),
            "kml": str(files["kml"]),
            **write_tracks(data, files["geojson"], files["kml"]),
        },
        "mesh": {"path": str(files["mesh"]), **write_mesh(data.world, files["mesh"], crs)},
    }
    _atomic(out_dir / "export.json", lambda tmp: Path(tmp).write_text(json.dumps(manifest, indent=2) + "\n"))
    return manifest


def _atomic(path: Path, write) -> None:
    """Run `write(tmp)` to a temporary name beside `path`, then rename it into place."""
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        if tmp.exists():
            tmp.unlink()
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        raise SiteError(f"cannot write {path}: {e.strerror or e}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
