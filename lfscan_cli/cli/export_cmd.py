"""`lfscan export RUN`: a flight's voxels, tracks and world surface as files GIS and point-cloud tools open."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, print_json, print_kv


def export(
    run: Annotated[Path, typer.Argument(help="Flight run folder (with coverage.npz).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Output folder [RUN/export].")] = None,
    mesh: Annotated[str, typer.Option("--mesh", help="Surface mesh format: ply or obj.")] = "ply",
    json_out: JsonOpt = False,
) -> None:
    """Export a flight: measured voxels as LAS, tracks and mission box as GeoJSON and KML, world surface mesh.

    voxels.las (LAS 1.4, WGS 84 / UTM of the site, CRS in the header; class 64 measured, 65 obstacle,
    extra dimension `measured`), tracks.geojson and tracks.kml (leader, follower, mission box; absolute
    altitudes), world_surface.ply (or .obj; same UTM CRS) and export.json.

    \b
    Example:
      lfscan export runs/fly-20261213-165029
      lfscan export runs/fly-20261213-165029 -o site-export --mesh obj --json
    """
    from lfscan_cli.sites.export import export_run

    manifest = export_run(run, out if out is not None else Path(run) / "export", mesh_format=mesh)
    if json_out:
        print_json(manifest)
        return
    las, tr, me = manifest["las"], manifest["tracks"], manifest["mesh"]
    print_kv(
        "export",
        [
            ("folder", manifest["out_dir"]),
            ("CRS", manifest["crs"]),
            ("LAS", f"{las['path']} ({las['measured']} measured, {las['obstacle']} obstacle voxels)"),
            ("GeoJSON", f"{tr['geojson']} ({tr['tracks']} tracks + mission box)"),
            ("KML", tr["kml"]),
            ("mesh", f"{me['path']} ({me['faces']:,} triangles, {me['volume_m3']:,.0f} m^3 enclosed)"),
        ],
    )


def register(app: typer.Typer) -> None:
    app.command("export")(export)
