"""`lfscan plot [FIGURE] INPUT...`: draw the figures; with no figure named, every figure a run supports."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Annotated, Any

import typer

from lfscan_cli.cli.common import JsonOpt, info, print_json
from lfscan_cli.errors import ConfigError, LfscanError

# Figure name -> "module:function". Each function has the signature
#   fn(inputs: list[Path], out: Path | None, **options) -> list[Path]
# draws the figure(s) from the input files/folders, writes them (PNG by default, SVG/PDF by the
# extension of `out`) and returns the paths written. Options it does not use it ignores.
FIGURES: dict[str, str] = {
    "training": "lfscan_cli.plots.training:plot_training",
    "latency": "lfscan_cli.plots.latency:plot_latency",
    "trajectory": "lfscan_cli.plots.flight:plot_trajectory",
    "coverage": "lfscan_cli.plots.flight:plot_coverage",
}


def figures_for_run(run: Path) -> list[str]:
    """The figures a run folder supports: a flight folder (flight.tlog) or a training run (metrics)."""
    if (run / "flight.tlog").exists():
        return ["trajectory", "coverage", "latency"]
    if (run / "metrics.csv").exists() or (run / "metrics.jsonl").exists():
        return ["training"]
    raise ConfigError(f"{run} is neither a flight run folder (flight.tlog) nor a training run (metrics.csv)")


def _load(name: str) -> Any:
    mod, fn = FIGURES[name].split(":")
    draw = getattr(importlib.import_module(mod), fn)

    def draw_checked(paths: list[Path], out: Path | None, **opts: Any) -> list[Path]:
        try:
            return draw(paths, out, **opts)
        except OSError as e:  # an unwritable output path is the user's to fix, not a crash
            where = f" {e.filename}" if e.filename else ""
            raise ConfigError(f"cannot write the {name} figure{where}: {e.strerror or e}") from None

    return draw_checked


def plot(
    inputs: Annotated[
        list[str],
        typer.Argument(
            help="FIGURE (training, latency, trajectory, coverage) then input files/folders; or just a run folder."
        ),
    ],
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Output file (.png, .svg, .pdf) or folder.")
    ] = None,
    leader_sysid: Annotated[int | None, typer.Option(help="Leader system id (latency).")] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id (latency).")] = None,
    source: Annotated[
        str | None, typer.Option(help="Velocity source for latency (see lfscan latency).")
    ] = None,
    terrain: Annotated[
        bool, typer.Option("--terrain/--no-terrain", help="Draw the terrain (trajectory).")
    ] = True,
    smooth: Annotated[int, typer.Option(help="Smoothing window in episodes (training).")] = 50,
    json_out: JsonOpt = False,
) -> None:
    """Draw figures to PNG (or SVG/PDF by extension).

    \b
    Examples:
      lfscan plot runs/train-2026...             every figure the run supports
      lfscan plot training runs/train-2026... -o curve.png
      lfscan plot latency flight.tlog -o lag.png
      lfscan plot trajectory runs/fly-2026...
    """
    if not inputs:
        raise ConfigError("name a figure and its input, or a run folder")
    opts = dict(
        leader_sysid=leader_sysid,
        follower_sysid=follower_sysid,
        source=source,
        terrain=terrain,
        smooth=smooth,
    )
    written: list[Path] = []
    skipped: list[dict[str, str]] = []
    if inputs[0] in FIGURES:
        name, paths = inputs[0], [Path(p) for p in inputs[1:]]
        if not paths:
            raise ConfigError(f"'lfscan plot {name}' needs an input file or folder")
        for p in paths:
            if not p.exists():
                raise ConfigError(f"no such file or folder: {p}")
        written += _load(name)(paths, out, **opts)
    else:
        for p in map(Path, inputs):
            if not p.is_dir():
                raise ConfigError(f"'{p}' is not a figure name ({', '.join(FIGURES)}) nor a run folder")
            folder_out = out if out is not None else p
            drawn_here = 0
            first_error: LfscanError | None = None
            for name in figures_for_run(p):
                # A run supports a figure only if its data allows it (a 3-step flight has too
                # little overlap for the latency sweep): draw the rest and say what was left out.
                try:
                    paths_written = _load(name)([p], folder_out, **opts)
                except LfscanError as e:
                    first_error = first_error or e
                    skipped.append({"run": str(p), "figure": name, "reason": " ".join(str(e).split())})
                    continue
                written += paths_written
                drawn_here += len(paths_written)
            if drawn_here == 0 and first_error is not None:
                raise first_error
    if json_out:
        print_json({"written": [str(w) for w in written], "skipped": skipped})
    else:
        for w in written:
            info(f"wrote {w}")
        for sk in skipped:
            info(f"skipped the {sk['figure']} figure of {sk['run']}: {sk['reason']}")


def register(app: typer.Typer) -> None:
    app.command("plot")(plot)
