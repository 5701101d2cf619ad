"""The latency figures: the paper's Figure 2 (MAE against follower shift) and Figure 3 (the speeds).

`plot_latency(inputs, out)` takes what `lfscan latency` takes (a run folder, one tlog with both
vehicles, or LEADER FOLLOWER logs) and writes two files:

- `latency_mae.png` (column width): mean absolute speed difference against the follower shift, the
  minimum marked, the bootstrap 95 % interval shaded;
- `latency_speed.png` (page width): leader and follower speed against time in two panels sharing
  the time axis: (a) as flown, (b) the follower shifted back by the estimate (it lies on the
  leader's curve when the follower follows). The raw follower is never drawn under the shifted one.
  A whole mission holds dozens of manoeuvres, too dense to read: by default the figure shows the
  30 s where the leader's speed varies most (`window_s`), or `from_s`..`to_s` (seconds on the
  figure's time axis, from the start of the compared span).

With `out` None they go next to the (first) input (into it for a folder); with `out` a folder, into
it; with `out` a file such as `lag.svg`, to `lag_mae.svg` and `lag_speed.svg` (PNG, SVG or PDF).
Colours are the shared ones (leader blue, follower vermillion); no title unless `title` is given.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import ConfigError
from lfscan_cli.plots.style import (
    COLUMN_IN,
    FOLLOWER_COLOR,
    FORMATS,
    LEADER_COLOR,
    NEUTRAL_COLOR,
    PAGE_IN,
    check_format,
    default_ext,
    figure_style,
    save,
)

__all__ = ["FOLLOWER_COLOR", "FORMATS", "LEADER_COLOR", "auto_window", "plot_latency"]

AUTO_WINDOW_S = 30.0


def _targets(inputs: list[Path], out: Path | None, ext: str = ".png") -> tuple[Path, Path]:
    if out is None:
        first = inputs[0]
        folder = first if first.is_dir() else first.parent
        return folder / f"latency_mae{ext}", folder / f"latency_speed{ext}"
    if out.suffix:
        check_format(out)
        return out.with_name(f"{out.stem}_mae{out.suffix}"), out.with_name(f"{out.stem}_speed{out.suffix}")
    return out / f"latency_mae{ext}", out / f"latency_speed{ext}"


def auto_window(t_s: np.ndarray, speed: np.ndarray, window_s: float = AUTO_WINDOW_S) -> tuple[float, float]:
    """The `window_s` stretch of (t_s, speed) with the most manoeuvring: the largest total speed change.

    `t_s` increasing; NaN speeds are ignored. A series shorter than 1.5 windows is shown whole.
    """
    ok = np.isfinite(speed)
    t, v = t_s[ok], speed[ok]
    if t.size < 2 or t[-1] - t[0] <= 1.5 * window_s:
        return (float(t_s[0]), float(t_s[-1])) if t_s.size else (0.0, 1.0)
    step = 0.1
    grid = np.arange(t[0], t[-1], step)
    change = np.abs(np.diff(np.interp(grid, t, v)))
    n = max(1, int(round(window_s / step)))
    c = np.cumsum(np.insert(change, 0, 0.0))
    i = int(np.argmax(c[n:] - c[:-n]))
    return float(grid[i]), float(grid[i] + window_s)


def _window(res: Any, t0: float, options: dict[str, Any]) -> tuple[float, float]:
    end = float(res.grid_t_s[-1]) - t0 + float(res.shifts_s[-1])
    lo, hi = options.get("from_s"), options.get("to_s")
    if lo is None and hi is None:
        grid = np.asarray(res.grid_t_s, dtype=np.float64) - t0
        lead = (
            res.leader_speed_grid
            if res.leader_speed_grid is not None
            else np.interp(res.grid_t_s, res.leader_t_s, res.leader_speed)
        )
        return auto_window(
            grid, np.asarray(lead, dtype=np.float64), float(options.get("window_s") or AUTO_WINDOW_S)
        )
    lo = 0.0 if lo is None else float(lo)
    hi = end if hi is None else float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise ConfigError(f"--from-s {lo:g} must be below --to-s {hi:g}")
    if lo >= end or hi <= 0:
        raise ConfigError(f"the window {lo:g}..{hi:g} s lies outside the compared span 0..{end:.1f} s")
    return lo, hi


def plot_latency(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Compute the latency of `inputs` and draw Figure 2 and Figure 3; returns the two files written.

    Options used: leader_sysid, follower_sysid, source (as for `lfscan latency`), config (a
    LatencyConfig), result (an already computed LatencyResult: then `inputs` only names the output),
    from_s / to_s / window_s (the speed figure's time window, see the module docstring), title
    (none by default), format (the extension of default names).
    """
    from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs

    mae_path, speed_path = _targets(inputs, out, default_ext(options))
    res = options.get("result")
    if res is None:
        res = latency_from_logs(
            list(inputs),
            leader_sysid=options.get("leader_sysid"),
            follower_sysid=options.get("follower_sysid"),
            source=options.get("source"),
            config=options.get("config") or LatencyConfig(),
        )
    assert res.grid_t_s is not None and res.leader_t_s is not None and res.follower_t_s is not None
    assert res.leader_speed is not None and res.follower_speed is not None
    t0 = float(res.grid_t_s[0])
    lo_s, hi_s = _window(res, t0, options)
    title = options.get("title")
    with figure_style() as plt:
        _draw_mae(plt, res, title, mae_path)
        _draw_speed(plt, res, title, t0, lo_s, hi_s, speed_path)
    return [mae_path, speed_path]


def _draw_mae(plt: Any, res: Any, title: str | None, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(COLUMN_IN, COLUMN_IN * 0.7))
    ax.plot(res.shifts_s, res.mae, color=NEUTRAL_COLOR, lw=1.2, label="MAE of speed")
    lo, hi = res.ci95_s
    if math.isfinite(lo) and math.isfinite(hi):
        ax.axvspan(lo, hi, color=FOLLOWER_COLOR, alpha=0.2, lw=0, label=f"95 % interval {lo:.2f}..{hi:.2f} s")
    ax.axvline(res.latency_s, color=FOLLOWER_COLOR, lw=0.8, ls="--")
    ax.plot(
        [res.latency_s],
        [res.mae_at_min],
        "o",
        color=FOLLOWER_COLOR,
        ms=5,
        clip_on=False,  # a minimum on the sweep's edge stays visible
        label=f"minimum: lag {res.latency_s:.3f} s",
    )
    ax.set_xlabel("follower shift (s)")
    ax.set_ylabel("mean absolute speed\ndifference (m/s)")
    ax.set_xlim(res.shifts_s[0], res.shifts_s[-1])
    ymax = float(np.nanmax(res.mae))
    headroom = 1.08 if res.following else 1.3  # room for the verdict box
    ax.set_ylim(0, ymax * headroom if ymax > 0 else 1)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(str(title))
    if not res.following:
        ax.text(
            0.5,
            0.96,
            res.verdict,
            transform=ax.transAxes,
            ha="center",
            va="top",
            wrap=True,
            color="#8a2b00",
            bbox=dict(boxstyle="round", fc="#fff3e0", ec="#e0a060"),
        )
    ax.legend(loc="best")
    save(fig, path)


def _draw_speed(
    plt: Any, res: Any, title: str | None, t0: float, lo_s: float, hi_s: float, path: Path
) -> None:
    lt, lv = res.leader_t_s - t0, res.leader_speed
    ft, fv = res.follower_t_s - t0, res.follower_speed
    lag = float(res.latency_s)
    fig, (ax_a, ax_b) = plt.subplots(2, 1, sharex=True, figsize=(PAGE_IN, PAGE_IN * 0.42))
    pad = 1.0
    in_l = (lt >= lo_s - pad) & (lt <= hi_s + pad)
    in_f = (ft >= lo_s - pad) & (ft <= hi_s + pad + lag)
    for ax in (ax_a, ax_b):
        ax.plot(lt[in_l], lv[in_l], color=LEADER_COLOR, lw=1.2, label=f"leader (sysid {res.leader_sysid})")
    ax_a.plot(
        ft[in_f], fv[in_f], color=FOLLOWER_COLOR, lw=1.2, label=f"follower (sysid {res.follower_sysid})"
    )
    ax_b.plot(
        ft[in_f] - lag,
        fv[in_f],
        color=FOLLOWER_COLOR,
        lw=1.2,
        ls=(0, (4, 1.5)),
        label=f"follower, {lag:.3f} s earlier",
    )
    speed_kind = "horizontal speed" if res.config.horizontal_only else "speed"
    shown = np.concatenate([lv[in_l], fv[in_f]])
    top = float(np.nanmax(shown)) if shown.size else 1.0
    for ax, tag in ((ax_a, "(a) as flown"), (ax_b, "(b) follower shifted back by the lag")):
        ax.set_ylabel(f"{speed_kind} (m/s)")
        ax.set_ylim(min(0.0, float(np.nanmin(shown)) if shown.size else 0.0), top * 1.35 if top > 0 else 1.0)
        ax.grid(alpha=0.3)
        ax.text(0.005, 0.95, tag, transform=ax.transAxes, ha="left", va="top")
        ax.legend(loc="upper right", ncol=2, frameon=False)
    ax_b.set_xlim(lo_s, hi_s)
    ax_b.set_xlabel(f"time since {_utc(t0)} (s)")
    if title:
        ax_a.set_title(str(title))
    fig.align_ylabels([ax_a, ax_b])
    save(fig, path)


def _utc(t: float) -> str:
    from datetime import UTC, datetime

    if t > 1e8:  # a UNIX time, not seconds since boot
        return datetime.fromtimestamp(t, tz=UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return f"boot + {t:.1f} s"
