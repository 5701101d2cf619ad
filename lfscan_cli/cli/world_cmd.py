"""`lfscan world generate` and `lfscan world info`: procedural voxel worlds and what they hold."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, print_json, print_kv
from lfscan_cli.errors import ConfigError

world_app = typer.Typer(
    help="Voxel worlds: generate one from a seed, or show what a world file holds.\n\n"
    "\b\nExample:\n  lfscan world generate --seed 7 -o world.npz\n  lfscan world info world.npz",
    no_args_is_help=True,
    rich_markup_mode=None,
)

_HEIGHT_CHARS = "0123456789abcdefghijklmnopqrstuvwxyz"
_FIGURE_FORMATS = (".png", ".svg", ".pdf")


def _parse_size(text: str) -> tuple[int, int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ConfigError(f"--size must look like 32x32x16 (north x east x up voxels), got {text!r}")
    return int(m.group(1)), int(m.group(2)), int(m.group(3))


def _summary(world, path: Path | None) -> dict:
    x, y, z = world.shape
    top = world.ground_top_vox()
    return {
        "path": str(path) if path else None,
        "size_vox": [x, y, z],
        "voxel_m": world.voxel_m,
        "extent_m": [x * world.voxel_m, y * world.voxel_m, z * world.voxel_m],
        "origin_lla": list(world.origin_lla),
        "free_voxels": world.free_count,
        "free_volume_m3": world.free_volume_m3,
        "obstacle_fraction": world.obstacle_fraction,
        "ground_top_vox_min": int(top.min()),
        "ground_top_vox_max": int(top.max()),
        "digest": world.digest(),
    }


def height_preview(world) -> str:
    """Top-down text map: one character per column = height of its top (0-9 then a-z), north up."""
    top = world.ground_top_vox()
    rows = []
    for n in range(top.shape[0] - 1, -1, -1):  # north at the top of the text
        rows.append("".join(_HEIGHT_CHARS[min(int(v), len(_HEIGHT_CHARS) - 1)] for v in top[n]))
    return "\n".join(rows)


def _write_png(world, png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lfscan_cli.errors import WorldError

    if png.suffix.lower() not in _FIGURE_FORMATS:
        raise WorldError(
            f"--png {png}: unsupported image format {png.suffix or '(no extension)'!r} "
            f"(use {', '.join(_FIGURE_FORMATS)})"
        )
    top = world.ground_top_vox()
    x, y, _ = world.shape
    fig, ax = plt.subplots(figsize=(5, 4.5))
    im = ax.imshow(
        top * world.voxel_m,
        origin="lower",
        extent=(0, y * world.voxel_m, 0, x * world.voxel_m),
        cmap="terrain",
    )
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("top of terrain and obstacles")
    fig.colorbar(im, ax=ax, label="height above grid bottom (m)")
    fig.tight_layout()
    try:
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=120)
    except OSError as e:
        raise WorldError(f"cannot write {png}: {e.strerror or e}") from None
    finally:
        plt.close(fig)
    return png


@world_app.command("generate")
def generate(
    seed: Annotated[int, typer.Option(help="World seed (same seed -> same world on any machine).")] = 0,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .npz file.")] = Path("world.npz"),
    config: Annotated[
        Path | None,
        typer.Option("--config", help="TOML file whose [world] (or [env.world]) table sets the parameters."),
    ] = None,
    size: Annotated[str | None, typer.Option(help="Grid size north x east x up, voxels [32x32x16].")] = None,
    voxel_m: Annotated[float | None, typer.Option("--voxel-m", help="Voxel edge, metres [4].")] = None,
    hill_height_vox: Annotated[float | None, typer.Option(help="Terrain relief, voxels [5].")] = None,
    tree_density: Annotated[float | None, typer.Option(help="Trees per ground column [0.02].")] = None,
    building_density: Annotated[
        float | None, typer.Option(help="Buildings per ground column [0.004].")
    ] = None,
    origin: Annotated[
        str | None,
        typer.Option(help="LAT,LON,ALT of the grid's south-west-bottom corner (deg, deg, m AMSL)."),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing --out file.")] = False,
    json_out: JsonOpt = False,
) -> None:
    """Generate a procedural world (terrain, trees, buildings) and save it as .npz.

    Options override the --config file, which overrides the defaults. An existing --out file is
    refused unless --force.

    \b
    Examples:
      lfscan world generate --seed 7 -o world7.npz
      lfscan world generate --seed 3 --size 48x48x20 --voxel-m 2 -o big.npz --json
      lfscan world generate --config examples/train.toml --seed 1 -o w1.npz
    """
    from lfscan_cli.config import from_dict, load_toml
    from lfscan_cli.errors import ConfigError
    from lfscan_cli.world.grid import WorldConfig, generate_world, save_world

    if (out.exists() or out.is_symlink()) and not force:
        raise ConfigError(f"--out {out} exists: choose another file, or pass --force to replace it")
    table: dict = {}
    if config is not None:
        doc = load_toml(config)
        table = dict(doc.get("world") or (doc.get("env") or {}).get("world") or {})
    if size is not None:
        sn, se, su = _parse_size(size)
        table.update(size_n_vox=sn, size_e_vox=se, size_u_vox=su)
    for key, val in (
        ("voxel_m", voxel_m),
        ("hill_height_vox", hill_height_vox),
        ("tree_density", tree_density),
        ("building_density", building_density),
    ):
        if val is not None:
            table[key] = val
    if origin is not None:
        parts = origin.split(",")
        try:
            lat, lon, alt = (float(p) for p in parts)
        except ValueError:
            raise ConfigError(f"--origin must be LAT,LON,ALT, got {origin!r}") from None
        table.update(origin_lat_deg=lat, origin_lon_deg=lon, origin_alt_m=alt)
    cfg = from_dict(WorldConfig, table, where="world")
    world = generate_world(cfg, seed)
    path = save_world(world, out)
    summary = {"seed": seed, **_summary(world, path)}
    if json_out:
        print_json(summary)
        return
    _print_summary(summary)


@world_app.command("info")
def info_cmd(
    path: Annotated[Path, typer.Argument(help="World .npz file.")],
    png: Annotated[
        Path | None, typer.Option("--png", help="Also write a top-down height map image (.png, .svg, .pdf).")
    ] = None,
    preview: Annotated[
        bool, typer.Option("--preview/--no-preview", help="Print the text height map.")
    ] = True,
    json_out: JsonOpt = False,
) -> None:
    """Show a world file: size, voxel edge, origin, free volume, obstacle fraction, height map.

    The text preview has one character per column (north up, east right): the height of the top of
    terrain and obstacles in voxels, 0-9 then a-z.

    \b
    Examples:
      lfscan world info world.npz
      lfscan world info examples/world.npz --png preview.png --json
    """
    from lfscan_cli.world.grid import load_world

    world = load_world(path)
    summary = _summary(world, path)
    if png is not None:
        summary["png"] = str(_write_png(world, png))
    if json_out:
        summary["height_preview"] = height_preview(world).splitlines()
        print_json(summary)
        return
    _print_summary(summary)
    if preview:
        typer.echo("\ntop height per column (voxels; north up, east right):")
        typer.echo(height_preview(world))


def _print_summary(s: dict) -> None:
    x, y, z = s["size_vox"]
    lat, lon, alt = s["origin_lla"]
    pairs = [
        ("file", s["path"]),
        ("size (n x e x u)", f"{x} x {y} x {z} voxels"),
        ("voxel edge", f"{s['voxel_m']:g} m"),
        ("extent", " x ".join(f"{v:g}" for v in s["extent_m"]) + " m"),
        ("origin (SW bottom)", f"{lat:.6f}, {lon:.6f}, {alt:.1f} m AMSL"),
        ("free volume", f"{s['free_volume_m3']:,.0f} m^3 ({s['free_voxels']} voxels)"),
        ("obstacle fraction", f"{s['obstacle_fraction']:.3f}"),
        ("top height", f"{s['ground_top_vox_min']}..{s['ground_top_vox_max']} voxels"),
        ("digest", s["digest"][:16]),
    ]
    if "seed" in s:
        pairs.insert(0, ("seed", s["seed"]))
    if "png" in s:
        pairs.append(("png", s["png"]))
    print_kv("world", pairs)


def register(app: typer.Typer) -> None:
    """Add the `world` command group to the lfscan app."""
    from lfscan_cli.cli import world_import_cmd

    world_import_cmd.register(world_app)
    app.add_typer(world_app, name="world")
