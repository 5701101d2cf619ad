"""`import_site`: DEM, LiDAR and footprints -> a World in the local tangent plane of the box's origin.

Frames (shared/DESIGN.md): the world's origin is the geodetic south-west-bottom corner; north/east
are the axes of the local tangent plane at that corner (pymap3d), up its normal. Every input is
brought there through pyproj (input CRS -> WGS 84) and pymap3d (WGS 84 -> local NED).

Terrain: the DEM (per column the highest height under it), else the LiDAR ground class (per column
the highest ground point, empty columns from their nearest neighbour within `fill_m`), else a flat
ground at `flat_ground_m`. Everything under the ground surface is occupied (a voxel whose centre is
below it). Obstacles: LiDAR points at least `min_agl_m` above the ground, noise classes dropped, in
voxels that hold at least `min_points_per_voxel` of them; footprints extruded from the lowest ground
under them to their height. With `solid_below` (default) a column is solid from the ground up to its
highest obstacle voxel: LiDAR sees roofs and crowns, not what is under them, and a flight must not
slip under a roof it cannot see. The grid's bottom is one voxel below the lowest ground, its top
`top_m` above the highest ground or obstacle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from lfscan_cli.config import check, setting
from lfscan_cli.sites.box import Box
from lfscan_cli.sites.errors import SiteError
from lfscan_cli.world.grid import MAX_VOXELS, World

MAX_AXIS_VOX = 1024
"""Largest grid axis the scan environment takes (WorldConfig's limit), voxels."""
MIN_AXIS_VOX = 4
"""Smallest grid axis the scan environment takes, voxels."""


@dataclass
class ImportConfig:
    """How inputs become voxels (lengths in metres); the `[site]` table of a TOML file."""

    TABLE: ClassVar[str] = "site"

    voxel_m: float = setting(4.0, gt=0, le=1000)
    """Voxel edge, metres."""
    top_m: float = setting(60.0, gt=0, le=10_000)
    """Airspace above the highest ground or obstacle in the box, metres."""
    min_points_per_voxel: int = setting(2, ge=1, le=1_000_000)
    """Obstacle points a voxel needs to count as occupied (against stray returns)."""
    min_agl_m: float = setting(1.0, ge=0, le=1000)
    """Points lower than this above the ground are ground clutter, not obstacles, metres."""
    default_building_height_m: float = setting(10.0, gt=0, le=1000)
    """Height of a footprint with neither `height` nor `building:levels`, metres."""
    level_m: float = setting(3.0, gt=0, le=100)
    """Height of one storey for `building:levels`, metres."""
    fill_m: float = setting(20.0, ge=0, le=100_000)
    """Farthest a nodata pixel or an empty ground column is filled from its neighbours, metres."""
    solid_below: bool = True
    """Fill each column from the ground up to its highest obstacle voxel."""
    flat_ground_m: float | None = setting(None, ge=-500, le=9000)
    """Flat ground at this altitude (metres AMSL) when neither a DEM nor LiDAR ground is used."""
    max_voxels: int = setting(MAX_VOXELS, ge=1, le=1 << 34)
    """Refuse grids with more voxels than this."""
    ground_classes: tuple[int, ...] = setting((2, 9, 11), ge=0, le=255)
    """ASPRS classes that are the surface (ground, water, road surface), never obstacles."""
    noise_classes: tuple[int, ...] = setting((7, 18), ge=0, le=255)
    """ASPRS classes dropped (low and high noise)."""

    def __post_init__(self) -> None:
        # The bad inputs a user types most, in the words of the command's options; then the rest.
        for name, option in (("voxel_m", "--voxel-m"), ("top_m", "--top-m")):
            v = getattr(self, name)
            if isinstance(v, int | float) and not isinstance(v, bool) and not (math.isfinite(v) and v > 0):
                raise SiteError(f"{option} must be a positive length in metres, got {v:g}")
        check(self)


@dataclass
class SiteImport:
    """An imported world with what was read to make it."""

    world: World
    """The voxel world (occupied[n, e, u], voxel_m, origin_lla of the south-west-bottom corner)."""
    sources: list[dict]
    """Per input: path, kind, crs, pixels or points used, bounds in lon/lat."""
    ground_up_m: np.ndarray
    """(X, Y) ground surface per column, metres above the grid bottom."""
    ground_from: str
    """'dem', 'lidar ground class' or 'flat'."""
    stats: dict = field(default_factory=dict)
    """Counts of what went where (obstacle points, voxels, buildings)."""


def import_site(
    box: Box,
    config: ImportConfig,
    *,
    dem: Path | None = None,
    points: list[Path] | tuple[Path, ...] = (),
    buildings: list[Path] | tuple[Path, ...] = (),
    crs_option=None,
    z_option_m: float | None = None,
) -> SiteImport:
    """Build a World of `box` from the inputs (see the module docstring). Raises SiteError."""
    from lfscan_cli.sites.dem import read_dem
    from lfscan_cli.sites.footprints import read_footprints
    from lfscan_cli.sites.points import concat, read_points

    v = float(config.voxel_m)
    if dem is None and not points and config.flat_ground_m is None:
        raise SiteError("give --dem, --points (their ground class is the terrain) or --ground-alt-m")
    if dem is not None and config.flat_ground_m is not None:
        raise SiteError("--dem and --ground-alt-m both give the terrain; use one")
    box = box.snapped(v)
    x, y = box.shape(v)
    _check_size(x, y, max(MIN_AXIS_VOX, math.ceil(config.top_m / v) + 1), config, early=True)

    sources: list[dict] = []
    clon, clat = box.column_lonlat(v, 1)
    clon, clat = clon[:, :, 0, 0], clat[:, :, 0, 0]
    stats: dict = {}

    # --- inputs ---
    dem_s = None
    if dem is not None:
        dem_s = read_dem(dem, box, v, crs_option=crs_option, z_option_m=z_option_m, fill_m=config.fill_m)
        sources.append(dem_s.source)
    pts = None
    if points:
        pts = concat([read_points(p, box, crs_option=crs_option, z_option_m=z_option_m) for p in points])
        sources.extend(pts.sources)
    fps = [
        read_footprints(
            b,
            box,
            crs_option=crs_option,
            default_height_m=config.default_building_height_m,
            level_m=config.level_m,
        )
        for b in buildings
    ]
    sources.extend(f.source for f in fps)

    # --- terrain, as 'up' in the origin's tangent plane (origin at height 0) ---
    if dem_s is not None:
        _, _, ground_up0 = box.to_ned(clon, clat, dem_s.ground_h_m)
        ground_from = "dem"
    elif config.flat_ground_m is not None:
        _, _, ground_up0 = box.to_ned(clon, clat, np.full(clon.shape, float(config.flat_ground_m)))
        ground_from = "flat"
    else:
        assert pts is not None
        ground_up0 = _ground_from_points(pts, box, v, config, points)
        ground_from = "lidar ground class"
    ground_up0 = np.asarray(ground_up0, dtype=np.float64)
    bottom = float(ground_up0.min()) - v
    col_top = ground_up0 - bottom  # solid top per column, metres above the bottom

    # --- obstacles from points ---
    obstacle_idx = np.zeros(0, dtype=np.int64)
    if pts is not None:
        ci = np.minimum((pts.north_m / v).astype(np.int64), x - 1)
        cj = np.minimum((pts.east_m / v).astype(np.int64), y - 1)
        cls = pts.classification
        noise = np.isin(cls, config.noise_classes)
        surface = np.isin(cls, config.ground_classes)
        agl = pts.up_m - ground_up0[ci, cj]
        cand = ~noise & ~surface & (agl >= config.min_agl_m)
        stats.update(
            points_in_box=int(len(cls)),
            points_noise=int(noise.sum()),
            points_surface=int(surface.sum()),
            points_near_or_below_ground=int((~noise & ~surface & (agl < config.min_agl_m)).sum()),
            points_obstacle=int(cand.sum()),
        )
        if cand.any():
            uu = np.floor((pts.up_m[cand] - bottom) / v).astype(np.int64)
            zmax = int(uu.max()) + 1
            from lfscan_cli.sites.voxelize import voxel_counts

            ijk = np.stack([ci[cand], cj[cand], uu], axis=1)
            idx, counts = voxel_counts(ijk, (x, y, zmax))
            keep = idx[counts >= config.min_points_per_voxel]
            stats["obstacle_voxels_from_points"] = int(len(keep))
            stats["obstacle_voxels_below_min_points"] = int(len(idx) - len(keep))
            ki, kj, ku = np.unravel_index(keep, (x, y, zmax))
            obstacle_idx = np.stack([ki, kj, ku], axis=1).astype(np.int64)
            if config.solid_below and len(keep):
                top_u = np.full(x * y, -1, dtype=np.int64)
                np.maximum.at(top_u, ki * y + kj, ku)
                top_u = top_u.reshape(x, y)
                col_top = np.where(top_u >= 0, np.maximum(col_top, (top_u + 0.5) * v + 1e-6), col_top)

    # --- footprints ---
    n_bld_cols = 0
    for f in fps:
        bt = _building_tops(f, ground_up0 - bottom, x, y, v)
        n_bld_cols += int(np.count_nonzero(bt > 0))
        col_top = np.maximum(col_top, bt)
    if fps:
        stats["building_columns"] = n_bld_cols

    highest = float(col_top.max())
    if len(obstacle_idx):
        highest = max(highest, float((obstacle_idx[:, 2].max() + 1) * v))
    z = math.ceil((highest + config.top_m) / v - 1e-9)
    _check_size(x, y, z, config, early=False)

    centres = (np.arange(z) + 0.5) * v
    occupied = centres[None, None, :] < col_top[:, :, None]
    if len(obstacle_idx) and not config.solid_below:
        occupied[obstacle_idx[:, 0], obstacle_idx[:, 1], obstacle_idx[:, 2]] = True
    world = World(occupied=occupied, voxel_m=v, origin_lla=(box.origin_lat_deg, box.origin_lon_deg, bottom))
    for s in sources:
        s.setdefault("used_for", _used_for(s["kind"], ground_from))
    return SiteImport(
        world=world, sources=sources, ground_up_m=ground_up0 - bottom, ground_from=ground_from, stats=stats
    )


def _used_for(kind: str, ground_from: str) -> str:
    if kind == "dem":
        return "terrain"
    if kind == "points":
        return "terrain and obstacles" if ground_from == "lidar ground class" else "obstacles"
    return "buildings"


def _check_size(x: int, y: int, z: int, config: ImportConfig, *, early: bool) -> None:
    n = x * y * z
    at_least = "at least " if early else ""
    what = f"{at_least}{x} x {y} x {z} = {n:,} voxels (north x east x up, {config.voxel_m:g} m voxels)"
    if n > config.max_voxels:
        raise SiteError(
            f"the grid would be {what}, more than the cap of {config.max_voxels:,}: use larger --voxel-m, "
            "a smaller box or a lower --top-m"
        )
    if max(x, y, z) > MAX_AXIS_VOX:
        raise SiteError(
            f"the grid would be {what}; an axis may have at most {MAX_AXIS_VOX} voxels: use larger --voxel-m"
        )
    if min(x, y) < MIN_AXIS_VOX:
        raise SiteError(
            f"the grid would be {what}; each axis needs at least {MIN_AXIS_VOX} voxels: use a larger box"
        )
    if z < MIN_AXIS_VOX:
        raise SiteError(f"the grid would be {what}; up needs at least {MIN_AXIS_VOX} voxels: raise --top-m")


def _ground_from_points(pts, box: Box, v: float, config: ImportConfig, paths) -> np.ndarray:
    """Per column the highest ground/water/road point; empty columns from the nearest one within fill_m."""
    from scipy import ndimage

    x, y = box.shape(v)
    g = np.isin(pts.classification, config.ground_classes)
    if not g.any():
        names = ", ".join(str(p) for p in paths)
        classes = ", ".join(str(c) for c in config.ground_classes)
        raise SiteError(
            f"--points {names} has no ground points (classes {classes}) in the box; give --dem or --ground-alt-m"
        )
    ci = np.minimum((pts.north_m[g] / v).astype(np.int64), x - 1)
    cj = np.minimum((pts.east_m[g] / v).astype(np.int64), y - 1)
    top = np.full(x * y, -np.inf)
    np.maximum.at(top, ci * y + cj, pts.up_m[g])
    top = top.reshape(x, y)
    empty = ~np.isfinite(top)
    if empty.any():
        dist, (ni, nj) = ndimage.distance_transform_edt(empty, return_indices=True)
        far = dist * v > config.fill_m
        if far.any():
            raise SiteError(
                f"the LiDAR ground class leaves {int(far.sum())} of {far.size} columns of the box farther than "
                f"--fill-m {config.fill_m:g} m from any ground point: give --dem, a larger --fill-m or a smaller box"
            )
        top = top[ni, nj]
    return top


def _building_tops(f, ground_up: np.ndarray, x: int, y: int, v: float) -> np.ndarray:
    """(X, Y) solid top (metres above the grid bottom) of footprint columns, 0 elsewhere.

    A column belongs to a footprint when the polygon touches it (rasterio all_touched: a building
    never shrinks). A building stands on the lowest ground under it; overlapping footprints keep
    the taller one.
    """
    from affine import Affine
    from rasterio.features import rasterize
    from scipy import ndimage

    order = np.argsort(f.height_m, kind="stable")  # tallest drawn last wins
    shapes = [(f.polygons[i], int(i) + 1) for i in order if not f.polygons[i].is_empty]
    labels = rasterize(
        shapes, out_shape=(x, y), transform=Affine(v, 0, 0, 0, v, 0), fill=0, all_touched=True, dtype="int32"
    )
    present = np.unique(labels[labels > 0])
    out = np.zeros((x, y))
    if len(present) == 0:
        return out
    base = np.asarray(ndimage.minimum(ground_up, labels=labels, index=present), dtype=np.float64)
    top_by_label = np.zeros(len(f.height_m) + 1)
    top_by_label[present] = base + f.height_m[present - 1]
    return top_by_label[labels]
