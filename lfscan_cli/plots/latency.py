"""The latency figures: the paper's Figure 2 (MAE against follower shift) and Figure 3 (the speeds).

`plot_latency(inputs, out)` takes what `lfscan latency` takes (a run folder, one tlog with both
vehicles, or LEADER FOLLOWER logs) and writes two files:

- `latency_mae.png`: mean absolute speed difference against the follower shift, the minimum marked,
  the bootstrap 95 % interval shaded, MAE at zero shift for comparison;
- `latency_speed.png`: leader and follower speed against time, and the follower shifted back by the
  estimate (it should lie on the leader's curve when the follower follows).

With `out` None they go next to the (first) input (into it for a folder); with `out` a folder, into
it; with `out` a file such as `lag.svg`, to `lag_mae.svg` and `lag_speed.svg` (PNG, SVG or PDF).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import ConfigError

FORMATS = (".png", ".svg", ".pdf")
LEADER_COLOR = "#1f77b4"
FOLLOWER_COLOR = "#d62728"


def _targets(inputs: list[Path], out: Path | None) -> tuple[Path, Path]:
    if out is None:
        first = inputs[0]
        folder = first if first.is_dir() else first.parent
        return folder / "latency_mae.png", folder / "latency_speed.png"
    if out.suffix:
        if out.suffix.lower() not in FORMATS:
            raise ConfigError(f"unsupported figure format {out.suffix!r} (use {', '.join(FORMATS)})")
        return out.with_name(f"{out.stem}_mae{out.suffix}"), out.with_name(f"{out.stem}_speed{out.suffix}")
    return out / "latency_mae.png", out / "latency_speed.png"


def plot_latency(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Compute the latency of `inputs` and draw Figure 2 and Figure 3; returns the two files written.

    Options used: leader_sysid, follower_sysid, source (as for `lfscan latency`), config (a
    LatencyConfig), result (an already computed LatencyResult: then `inputs` only names the output).
    """
    from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs

    mae_path, speed_path = _targets(inputs, out)
    res = options.get("result")
    if res is None:
        res = latency_from_logs(
            list(inputs),
            leader_sysid=options.get("leader_sysid"),
            follower_sysid=options.get("follower_sysid"),
            source=options.get("source"),
            config=options.get("config") or LatencyConfig(),
        )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mae_path.parent.mkdir(parents=True, exist_ok=True)
    title = _title(res)

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    ax.plot(res.shifts_s, res.mae, color="black", lw=1.4, label="MAE of speed")
    lo, hi = res.ci95_s
    if math.isfinite(lo) and math.isfinite(hi):
        ax.axvspan(lo, hi, color=FOLLOWER_COLOR, alpha=0.18, lw=0, label=f"95 % CI {lo:.3f}..{hi:.3f} s")
    ax.axvline(res.latency_s, color=FOLLOWER_COLOR, lw=1.0, ls="--")
    ax.plot(
        [res.latency_s],
        [res.mae_at_min],
        "o",
        color=FOLLOWER_COLOR,
        ms=7,
        clip_on=False,  # a minimum on the sweep's edge stays visible
        label=f"minimum {res.latency_s:.3f} s",
    )
    ax.set_xlabel("follower shift (s)")
    ax.set_ylabel("mean absolute speed difference (m/s)")
    ax.set_xlim(res.shifts_s[0], res.shifts_s[-1])
    ymax = float(np.nanmax(res.mae))
    headroom = 1.08 if res.following else 1.25  # room for the verdict box
    ax.set_ylim(0, ymax * headroom if ymax > 0 else 1)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    if not res.following:
        ax.text(
            0.5,
            0.95,
            res.verdict,
            transform=ax.transAxes,
            ha="center",
            va="top",
            fontsize=9,
            color="#8a2b00",
            bbox=dict(boxstyle="round", fc="#fff3e0", ec="#e0a060"),
        )
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(mae_path)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 4.5), dpi=120)
    assert res.grid_t_s is not None and res.leader_t_s is not None and res.follower_t_s is not None
    assert res.leader_speed is not None and res.follower_speed is not None
    t0 = float(res.grid_t_s[0])
    lt, lv = res.leader_t_s, res.leader_speed
    ft, fv = res.follower_t_s, res.follower_speed
    ax.plot(lt - t0, lv, color=LEADER_COLOR, lw=1.2, label=f"leader (sysid {res.leader_sysid})")
    ax.plot(
        ft - t0, fv, color=FOLLOWER_COLOR, lw=0.9, alpha=0.45, label=f"follower (sysid {res.follower_sysid})"
    )
    ax.plot(
        ft - t0 - res.latency_s,
        fv,
        color=FOLLOWER_COLOR,
        lw=1.2,
        ls="--",
        label=f"follower {res.latency_s:.3f} s earlier",
    )
    t_end = float(res.grid_t_s[-1]) + res.shifts_s[-1] - t0
    ax.set_xlim(0, max(t_end, 1e-3))
    ax.set_xlabel(f"time since {_utc(t0)} (s)")
    speed_kind = "horizontal speed" if res.config.horizontal_only else "speed (3D)"
    ax.set_ylabel(f"{speed_kind} (m/s)")
    ax.grid(alpha=0.3)
    top = float(np.nanmax(np.concatenate([lv, fv]))) if lv.size + fv.size else 1.0
    ax.set_ylim(
        min(0.0, float(np.nanmin(np.concatenate([lv, fv])))), top * 1.3 if top > 0 else 1.0
    )  # room for the legend
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(speed_path)
    plt.close(fig)
    return [mae_path, speed_path]


def _utc(t: float) -> str:
    from datetime import UTC, datetime

    if t > 1e8:  # a UNIX time, not seconds since boot
        return datetime.fromtimestamp(t, tz=UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    return f"boot + {t:.1f} s"


def _title(res: Any) -> str:
    lp = Path(res.leader.get("path", "")).name
    fp = Path(res.follower.get("path", "")).name
    src = res.leader.get("message", "")
    files = lp if lp == fp else f"{lp} / {fp}"
    head = (
        f"follower lag {res.latency_s:.3f} s"
        if res.following
        else f"best shift {res.latency_s:.3f} s (no confident lag)"
    )
    return f"{head}\n{files}, {src}"
