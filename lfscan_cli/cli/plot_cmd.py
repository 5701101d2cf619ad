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
    "gas": "lfscan_cli.plots.gas:plot_gas",
}


def figures_for_run(run: Path) -> list[str]:
    """The figures a run folder supports: a flight folder (flight.tlog) or a training run (metrics)."""
    if (run / "flight.tlog").exists():
        return ["trajectory", "coverage", "latency"] + (["gas"] if (run / "beams.csv").exists() else [])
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


FIGURE_HELP: dict[str, str] = {
    "training": """Usage: lfscan plot training RUN... [-o FILE] [--smooth N] [--title TEXT]

  The learning curve of a training run (its metrics.csv): episodic reward per
  finished episode (faint) and its moving average over --smooth episodes,
  with the smoothed coverage (fraction of the world's free voxels measured)
  on the right axis. Several runs overlay on one figure. Written to
  RUN/training.png unless -o names a file (.png, .svg, .pdf) or a folder.

  Examples:
    lfscan plot training runs/default
    lfscan plot training runs/default -o curve.pdf --smooth 100
""",
    "latency": """Usage: lfscan plot latency LOG... [-o FILE] [--from-s S --to-s S] [--title TEXT]

  The paper's Figures 2 and 3 from what lfscan latency reads (a flight run
  folder, one tlog with both vehicles, or LEADER FOLLOWER logs):
  latency_mae.png, the mean absolute speed difference against the follower
  shift with the minimum (the lag) and its 95 % interval; latency_speed.png,
  leader and follower speed as flown (a) and with the follower shifted back
  by the lag (b). The speed figure shows the 30 s where the leader's speed
  varies most, or --from-s..--to-s (seconds on its time axis). -o lag.svg
  writes lag_mae.svg and lag_speed.svg. --leader-sysid, --follower-sysid and
  --source as for lfscan latency.

  Examples:
    lfscan plot latency runs/fly-20261213-165029
    lfscan plot latency flight.tlog -o lag.pdf --from-s 20 --to-s 50
""",
    "trajectory": """Usage: lfscan plot trajectory RUN... [-o FILE] [--no-terrain] [--title TEXT]

  The paper's Figure 1 from a flight run folder (its coverage.npz): the 3D
  paths of leader (blue) and follower (vermillion) in metres east, north and
  up from the world's origin, start rings and end squares, equal axes, over
  the terrain and obstacle top surface with its colour bar (--no-terrain
  leaves it out). Written to RUN/trajectory.png unless -o names a file
  (.png, .svg, .pdf) or a folder.

  Examples:
    lfscan plot trajectory runs/fly-20261213-165029
    lfscan plot trajectory runs/fly-20261213-165029 -o fig1.pdf --no-terrain
""",
    "coverage": """Usage: lfscan plot coverage RUN... [-o FILE] [--title TEXT]

  What a flight measured (its coverage.npz): (a) the measured voxels in 3D
  over the terrain, (b) a top view with the share of each column's free
  voxels measured, the terrain height and both paths, (c) free against
  measured voxels per height layer. Written to RUN/coverage.png unless -o
  names a file (.png, .svg, .pdf) or a folder.

  Examples:
    lfscan plot coverage runs/fly-20261213-165029
    lfscan plot coverage runs/fly-20261213-165029 -o coverage.svg
""",
}


def _help_flag(ctx: typer.Context, _param: Any, value: bool) -> None:
    # Options are processed before arguments: note the request, the INPUT callback answers it.
    if value:
        ctx.meta["lfscan_plot_help"] = True


def _inputs(ctx: typer.Context, _param: Any, value: list[str] | None) -> list[str]:
    """After parsing: answer --help with the help of the figure named first, else plot's own."""
    if ctx.meta.get("lfscan_plot_help") and not ctx.resilient_parsing:
        if value and value[0] in FIGURE_HELP:
            typer.echo(FIGURE_HELP[value[0]].rstrip())
            typer.echo("\nOptions of every figure: lfscan plot --help")
        else:
            typer.echo(ctx.get_help())
        raise typer.Exit(0)
    return list(value or [])


def plot(
    inputs: Annotated[
        list[str] | None,
        typer.Argument(
            metavar="[FIGURE] INPUT...",
            callback=_inputs,
            help="FIGURE (training, latency, trajectory, coverage) then input files/folders; or just "
            "run folders for every figure they support.",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Output file (.png, .svg, .pdf: the format) or folder."),
    ] = None,
    fmt_: Annotated[
        str,
        typer.Option(
            "--format",
            metavar="<png|svg|pdf>",
            help="Format of the files lfscan names (into a run folder or an -o folder).",
        ),
    ] = "png",
    title: Annotated[
        str | None, typer.Option("--title", help="A title above the figure (default: none).")
    ] = None,
    leader_sysid: Annotated[int | None, typer.Option(help="Leader system id (latency).")] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id (latency).")] = None,
    source: Annotated[
        str | None, typer.Option(help="Velocity source for latency (see lfscan latency).")
    ] = None,
    from_s: Annotated[
        float | None,
        typer.Option("--from-s", help="Speed figure (latency): window start, s on its time axis."),
    ] = None,
    to_s: Annotated[
        float | None,
        typer.Option(
            "--to-s", help="Speed figure (latency): window end, s (default: the 30 s of most manoeuvring)."
        ),
    ] = None,
    terrain: Annotated[
        bool, typer.Option("--terrain/--no-terrain", help="Draw the terrain (trajectory, coverage).")
    ] = True,
    smooth: Annotated[int, typer.Option(help="Smoothing window in episodes (training).")] = 50,
    json_out: JsonOpt = False,
    _show_help: Annotated[
        bool,
        typer.Option(
            "--help",
            is_eager=False,
            expose_value=False,
            callback=_help_flag,
            help="Show this message (after a FIGURE: that figure's help) and exit.",
        ),
    ] = False,
) -> None:
    """Draw figures to PNG (or SVG/PDF by extension); `lfscan plot FIGURE --help` explains each.

    training: the learning curve; latency: the paper's Figures 2 (MAE against shift) and 3 (speeds);
    trajectory: Figure 1 (3D paths); coverage: what a flight measured. No title unless --title;
    sizes fit a journal column (3.5 in) or page (7.16 in).

    \b
    Examples:
      lfscan plot runs/default                          # every figure the run supports
      lfscan plot training runs/default -o curve.png
      lfscan plot latency flight.tlog -o lag.pdf
      lfscan plot runs/fly-20261213-165029 --format pdf
      lfscan plot trajectory runs/fly-20261213-165029 --title "Figure 1"
    """
    if not inputs:
        raise ConfigError("name a figure and its input, or a run folder")
    opts = dict(
        leader_sysid=leader_sysid,
        follower_sysid=follower_sysid,
        source=source,
        terrain=terrain,
        smooth=smooth,
        title=title,
        format=fmt_,
        from_s=from_s,
        to_s=to_s,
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
            names = figures_for_run(p)
            if out is not None and out.suffix and (len(names) > 1 or len(inputs) > 1):
                raise ConfigError(
                    f"-o {out} is one file, but {p} gives several figures: give a folder for -o "
                    f"(and --format {out.suffix.lstrip('.')} for that format), or name one figure"
                )
            for name in names:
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
    # Our own --help (not eager): it runs after FIGURE is parsed, so it can explain that figure.
    app.command("plot", context_settings={"help_option_names": []})(plot)
