"""The learning curve of a training run: episodic reward (raw and smoothed) and coverage."""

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


def _plot_training(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Draw one learning curve per run (several runs overlay on one figure when `out` is a file).

    Left axis: episodic reward per episode (faint) and its moving average over `smooth` episodes;
    right axis: smoothed coverage (fraction of free voxels measured). Returns the files written.
    """
    from lfscan_cli.plots import style

    plt = style.pyplot()
    window = options.get("smooth")
    window = 50 if window is None else int(window)
    if window < 1:
        raise ConfigError(f"--smooth must be at least 1 episode, got {window}")
    target = _target(inputs, out, style.default_ext(options))
    fig, ax = plt.subplots(figsize=(style.COLUMN_IN * 1.25, style.COLUMN_IN * 0.75))
    ax2 = ax.twinx()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    handles = []
    cov_max = 0.0
    for i, run in enumerate(inputs):
        m = read_metrics(run)
        # One run: reward black, coverage the measured-voxel green (blue/vermillion mean leader/follower).
        c = style.NEUTRAL_COLOR if len(inputs) == 1 else colors[i % len(colors)]
        label = run.name if len(inputs) > 1 else "reward"
        ax.plot(m["episode"], m["reward"], color=c, alpha=0.18, lw=0.7)
        (h,) = ax.plot(
            m["episode"], smooth(m["reward"], window), color=c, lw=1.2, label=f"{label} ({window}-ep mean)"
        )
        cov = smooth(m["coverage"], window)
        cov_max = max(cov_max, float(np.max(cov)))
        # One run: coverage in its own colour; several: the run's colour, dashed.
        c2 = style.MEASURED_COLOR if len(inputs) == 1 else c
        (h2,) = ax2.plot(m["episode"], cov, color=c2, lw=1.2, ls="--", label=f"coverage ({window}-ep mean)")
        handles += [h, h2]
    ax.set_xlabel("episode")
    ax.set_ylabel("episodic reward")
    ax2.set_ylabel("coverage (share of free voxels)")
    ax2.set_ylim(0, max(cov_max * 1.15, 1e-3))
    ax.grid(alpha=0.3)
    if options.get("title"):  # no run-folder title unless asked
        ax.set_title(str(options["title"]))
    ax.legend(handles=handles, loc="upper left", frameon=False)
    fig.tight_layout()
    return [style.save(fig, target)]


def _target(inputs: list[Path], out: Path | None, ext: str = ".png") -> Path:
    if out is None:
        base = inputs[0] if inputs[0].is_dir() else inputs[0].parent
        return base / f"training{ext}"
    if out.suffix.lower() in FORMATS:
        return out
    if out.suffix:
        raise ConfigError(f"unsupported figure format '{out.suffix}' (use {', '.join(FORMATS)})")
    return out / f"training{ext}"
