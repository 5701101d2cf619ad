"""`lfscan world import`: a world of a real site from a DEM, LiDAR point clouds and building footprints."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, print_json, print_table
from lfscan_cli.errors import ConfigError

_OPTION = {
    "voxel_m": "--voxel-m",
    "top_m": "--top-m",
    "min_points_per_voxel": "--min-points",
    "min_agl_m": "--min-agl-m",
    "default_building_height_m": "--building-height-m",
    "level_m": "--level-m",
    "fill_m": "--fill-m",
    "flat_ground_m": "--ground-alt-m",
    "max_voxels": "--max-voxels",
}


def _floats(text: str, n: int, option: str, shape: str) -> list[float]:
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise ConfigError(f"{option} must be {shape}, got {text!r}")
    return vals


def import_cmd(
    out: Annotated[Path, typer.Option("--out", "-o", help="World .npz to write.")],
    dem: Annotated[
        Path | None, typer.Option("--dem", help="Elevation raster (GeoTIFF DEM or DSM, one band).")
    ] = None,
    points: Annotated[
        list[Path] | None,
        typer.Option("--points", metavar="PATH", help="LiDAR point cloud (LAS/LAZ); repeat for several."),
    ] = None,
    buildings: Annotated[
        list[Path] | None,
        typer.Option(
            "--buildings",
            metavar="PATH",
            help="Building footprints (GeoJSON, GeoPackage, shapefile); repeatable.",
        ),
    ] = None,
    bbox: Annotated[str | None, typer.Option("--bbox", help="Box as S,W,N,E degrees (WGS 84).")] = None,
    center: Annotated[
        str | None, typer.Option("--center", help="Box centre LAT,LON (with --size-m).")
    ] = None,
    size_m: Annotated[
        str | None, typer.Option("--size-m", help="Box size NORTH,EAST metres (with --center).")
    ] = None,
    top_m: Annotated[
        float, typer.Option("--top-m", help="Airspace above the highest ground or obstacle, m.")
    ] = 60.0,
    voxel_m: Annotated[float, typer.Option("--voxel-m", help="Voxel edge, metres.")] = 4.0,
    crs: Annotated[
        str | None, typer.Option("--crs", help="CRS of inputs that carry none (e.g. EPSG:32632).")
    ] = None,
    z_unit: Annotated[
        str | None, typer.Option("--z-unit", help="Height unit of inputs that declare none: m, ft or ftUS.")
    ] = None,
    min_points: Annotated[
        int, typer.Option("--min-points", help="LiDAR points a voxel needs to be an obstacle.")
    ] = 2,
    min_agl_m: Annotated[
        float, typer.Option("--min-agl-m", help="Points lower than this above ground are not obstacles, m.")
    ] = 1.0,
    building_height_m: Annotated[
        float, typer.Option("--building-height-m", help="Height of footprints without height or levels, m.")
    ] = 10.0,
    level_m: Annotated[float, typer.Option("--level-m", help="Metres per storey for building:levels.")] = 3.0,
    fill_m: Annotated[
        float, typer.Option("--fill-m", help="Fill DEM nodata / empty ground columns up to this far, m.")
    ] = 20.0,
    ground_alt_m: Annotated[
        float | None, typer.Option("--ground-alt-m", help="Flat ground at this altitude AMSL (no DEM), m.")
    ] = None,
    solid_below: Annotated[
        bool,
        typer.Option("--solid-below/--no-solid-below", help="Fill columns from the ground up to obstacles."),
    ] = True,
    max_voxels: Annotated[int | None, typer.Option("--max-voxels", help="Refuse larger grids.")] = None,
    json_out: JsonOpt = False,
) -> None:
    """Import a real site: terrain from a DEM (or the LiDAR ground class), obstacles from LiDAR and footprints.

    The world is the same voxel grid `lfscan world generate` makes: occupied[n, e, u] in the local
    tangent plane of the box's south-west corner, bottom one voxel below the lowest ground, top
    --top-m above the highest ground or obstacle. Inputs may be in any CRS pyproj knows (the file's
    own; --crs where a file has none); heights in feet are converted. Nothing is written on an error.

    \b
    Example:
      lfscan world import --dem dem.tif --points cloud.laz --buildings osm.geojson \\
          --bbox 46.5045,-93.9220,46.5075,-93.9170 --voxel-m 4 -o site.npz
      lfscan world import --points autzen.laz --center 44.0507,-123.0712 --size-m 150,300 \\
          --voxel-m 2 -o autzen.npz --json
    """
    from lfscan_cli.cli.world_cmd import _print_summary, _summary, height_preview
    from lfscan_cli.sites import Box, ImportConfig, import_site
    from lfscan_cli.sites.crs import parse_crs_option, parse_z_unit_option
    from lfscan_cli.world.grid import MAX_VOXELS, save_world

    if (bbox is None) == (center is None):
        raise ConfigError(
            "give the box as --bbox S,W,N,E or as --center LAT,LON --size-m NORTH,EAST (one of them)"
        )
    if center is not None:
        if size_m is None:
            raise ConfigError("--center needs --size-m NORTH,EAST (metres)")
        lat, lon = _floats(center, 2, "--center", "LAT,LON")
        sn, se = _floats(size_m, 2, "--size-m", "NORTH,EAST metres")
        box = Box.from_center(lat, lon, sn, se)
    else:
        if size_m is not None:
            raise ConfigError("--size-m goes with --center, not --bbox")
        box = Box.from_bbox(*_floats(bbox or "", 4, "--bbox", "S,W,N,E degrees"))
    if out.is_dir():
        raise ConfigError(f"--out {out} is a directory; give a .npz file name")
    from lfscan_cli.config import ConfigFieldError

    try:
        config = ImportConfig(
            voxel_m=voxel_m,
            top_m=top_m,
            min_points_per_voxel=min_points,
            min_agl_m=min_agl_m,
            default_building_height_m=building_height_m,
            level_m=level_m,
            fill_m=fill_m,
            solid_below=solid_below,
            flat_ground_m=ground_alt_m,
            max_voxels=MAX_VOXELS if max_voxels is None else max_voxels,
        )
    except ConfigFieldError as e:
        # Name the option the user typed, not the config field behind it.
        raise ConfigError(f"{_OPTION.get(e.key, e.key)} {e.problem}") from None
    result = import_site(
        box,
        config,
        dem=dem,
        points=list(points or ()),
        buildings=list(buildings or ()),
        crs_option=parse_crs_option(crs),
        z_option_m=parse_z_unit_option(z_unit),
    )
    path = save_world(result.world, out)
    summary = _summary(result.world, path)
    if json_out:
        summary["height_preview"] = height_preview(result.world).splitlines()
        summary["sources"] = result.sources
        print_json(summary)
        return
    _print_summary(summary)
    rows = []
    for src in result.sources:
        if src["kind"] == "dem":
            used = f"{src['pixels_read']:,} pixels ({src['pixels_filled']:,} filled)"
        elif src["kind"] == "points":
            used = f"{src['points_in_box']:,} of {src['points_in_file']:,} points"
        else:
            used = f"{src['footprints_in_box']:,} of {src['features_in_file']:,} footprints"
        rows.append((src["kind"], Path(src["path"]).name, src["crs"], used, src["used_for"]))
    print_table(
        "sources (lon/lat bounds in --json)", ["kind", "file", "crs", "read in the box", "used for"], rows
    )


def register(world_app: typer.Typer) -> None:
    """Add `import` to the `world` command group."""
    world_app.command("import")(import_cmd)
