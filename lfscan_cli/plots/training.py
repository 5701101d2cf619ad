"""The learning curve of a training run: reward and coverage against env steps and episodes, update marks."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import ConfigError

FORMATS = (".png", ".svg", ".pdf")


def read_metrics(run: Path) -> dict[str, np.ndarray]:
    """Columns of `run/metrics.csv` (or a metrics.csv given directly) as float arrays."""
    path = run / "metrics.csv" if run.is_dir() else run
    if not path.is_file():
        raise ConfigError(f"{run} has no metrics.csv (is it a training run folder?)")
    try:
        with path.open("rb") as fb:
            head = fb.read(64)
        if b"\0" in head or (head and not _is_text(head)):
            from lfscan_cli.world.npz import describe_file

            raise ConfigError(f"{path} is not a metrics.csv (it is {describe_file(head)})")
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not a metrics.csv (not UTF-8 text)") from None
    except csv.Error as e:
        raise ConfigError(f"{path} is not a readable metrics.csv ({e})") from None
    except OSError as e:
        raise ConfigError(f"cannot read {path}: {e.strerror or e}") from None
    if not rows:
        raise ConfigError(f"{path} holds no finished episodes yet")
    cols: dict[str, np.ndarray] = {}
    for key in ("episode", "env_steps", "reward", "coverage"):
        if key not in rows[0]:
            raise ConfigError(f"{path} lacks the column '{key}'")
        try:
            cols[key] = np.array([float(r[key]) for r in rows])
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: column '{key}' holds a non-number") from None
    return cols


def _is_text(head: bytes) -> bool:
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        return e.start >= len(head) - 3  # a character cut at the end of the sniffed bytes
    return True


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over up to `window` points (shorter at the start, same length as x)."""
    window = max(1, int(window))
    c = np.cumsum(np.insert(x.astype(np.float64), 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_training(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """`_plot_training` in the shared look (plots/style.py: fonts, sizes, 300-dpi PNG)."""
    from lfscan_cli.plots import style

    with style.figure_style():
        return _plot_training(inputs, out, **options)


def read_updates(run: Path) -> dict[str, np.ndarray] | None:
    """`env_steps` and `episodes` of each PPO update from `run/updates.csv` (None if there is none)."""
    path = (run if run.is_dir() else run.parent) / "updates.csv"
    if not path.is_file():
        return None  # a run from before updates.csv existed: the curves are drawn without marks
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        return {k: np.array([float(r[k]) for r in rows]) for k in ("env_steps", "episodes")}
    except (UnicodeDecodeError, csv.Error, KeyError, TypeError, ValueError, OSError):
        return None  # the marks are an extra; a damaged updates.csv does not stop the curve


MAX_UPDATE_MARKS = 120
"""More updates than this are marked every k-th, so the marks stay a readable rug."""


def _plot_training(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Draw the learning curves of one or more runs against env steps (left) and episodes (right).

    Each panel: episodic reward per episode (faint) and its moving average over `smooth` episodes
    (left axis), smoothed coverage (share of free voxels measured, right axis, dashed), and a rug of
    ticks at the bottom where PPO updates happened (from updates.csv). Against env steps the curve
    shows what the training cost; against episodes, where short early episodes crowd the start, the
    rise of the first episodes is partly those finishing first. Returns the files written.
    """
    from lfscan_cli.plots import style

    plt = style.pyplot()
    window = options.get("smooth")
    window = 50 if window is None else int(window)
    if window < 1:
        raise ConfigError(f"--smooth must be at least 1 episode, got {window}")
    target = _target(inputs, out, style.default_ext(options))
    runs = [(run, read_metrics(run), read_updates(run)) for run in inputs]
    fig, axes = plt.subplots(1, 2, figsize=(style.PAGE_IN, style.COLUMN_IN * 0.8), sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    cov_max = max(float(np.max(smooth(m["coverage"], window))) for _, m, _ in runs)
    handles: list[Any] = []
    twins = []
    for panel, (ax, xkey, xlabel) in enumerate(
        zip(axes, ("env_steps", "episode"), ("env steps (all environments)", "episode"), strict=True)
    ):
        ax2 = ax.twinx()
        twins.append(ax2)
        for i, (run, m, ups) in enumerate(runs):
            # One run: reward black, coverage the measured-voxel green (blue/vermillion mean leader/follower).
            c = style.NEUTRAL_COLOR if len(runs) == 1 else colors[i % len(colors)]
            label = run.name if len(runs) > 1 else "reward"
            x = m[xkey]
            ax.plot(x, m["reward"], color=c, alpha=0.18, lw=0.7)
            (h,) = ax.plot(
                x, smooth(m["reward"], window), color=c, lw=1.2, label=f"{label} ({window}-ep mean)"
            )
            c2 = style.MEASURED_COLOR if len(runs) == 1 else c
            (h2,) = ax2.plot(
                x,
                smooth(m["coverage"], window),
                color=c2,
                lw=1.2,
                ls="--",
                label=f"coverage ({window}-ep mean)",
            )
            if panel == 0:
                handles += [h, h2]
            if ups is not None and len(ups["env_steps"]):
                ux = ups["env_steps" if xkey == "env_steps" else "episodes"]
                every = -(-len(ux) // MAX_UPDATE_MARKS)
                (hm,) = ax.plot(
                    ux[::every],
                    np.full(len(ux[::every]), 0.02),  # just above the axis, in axes units
                    "|",
                    color=c,
                    alpha=0.5,
                    ms=5,
                    mew=0.6,
                    transform=ax.get_xaxis_transform(),
                    clip_on=False,
                    label="PPO update" if every == 1 else f"PPO update (1 in {every} shown)",
                )
                if panel == 0 and i == 0:
                    handles.append(hm)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        ax.set_xlim(left=0)
        ax2.set_ylim(0, max(cov_max * 1.15, 1e-3))
    axes[0].set_ylabel("episodic reward")
    twins[1].set_ylabel("coverage (share of free voxels)")
    axes[0].xaxis.set_major_formatter(_count_formatter())
    if options.get("title"):  # no run-folder title unless asked
        fig.suptitle(str(options["title"]))
    axes[0].legend(handles=handles, loc="lower right", frameon=False)
    fig.tight_layout()
    return [style.save(fig, target)]


def _count_formatter() -> Any:
    """Tick labels 0, 250k, 1.5M instead of a 1e6 offset."""
    from matplotlib.ticker import FuncFormatter

    def fmt(x: float, _pos: int) -> str:
        if abs(x) >= 1e6:
            return f"{x / 1e6:g}M"
        if abs(x) >= 1e3:
            return f"{x / 1e3:g}k"
        return f"{x:g}"

    return FuncFormatter(fmt)


def _target(inputs: list[Path], out: Path | None, ext: str = ".png") -> Path:
    if out is None:
        base = inputs[0] if inputs[0].is_dir() else inputs[0].parent
        return base / f"training{ext}"
    if out.suffix.lower() in FORMATS:
        return out
    if out.suffix:
        raise ConfigError(f"unsupported figure format '{out.suffix}' (use {', '.join(FORMATS)})")
    return out / f"training{ext}"
