"""Message update intervals (how often a vehicle's position/velocity reached the logger)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


def quantile(x: np.ndarray, q: float) -> float:
    """Linear-interpolation quantile like np.quantile's default, for finite 1-D data.

    Written out because np.median/np.percentile import numpy.ma on first use (~50-90 ms), a large
    part of a whole `lfscan latency` run.
    """
    s = np.sort(np.asarray(x, dtype=np.float64).reshape(-1))
    if s.size == 0:
        return float("nan")
    pos = q * (s.size - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, s.size - 1)
    return float(s[lo] + (s[hi] - s[lo]) * (pos - lo))


@dataclass(frozen=True)
class IntervalStats:
    """Spacing of consecutive samples of one message stream, in seconds."""

    message: str
    clock: str
    """'receive' (tlog stamps: when the logger got the message) or 'boot'/'gps' (the vehicle's own log)."""
    n: int
    median_s: float
    mean_s: float
    p95_s: float
    max_s: float
    hz: float
    """1 / mean interval."""

    def to_dict(self) -> dict:
        return asdict(self)


def interval_stats(t_s: np.ndarray, message: str, clock: str) -> IntervalStats:
    """Interval statistics of sample times `t_s` (seconds, any clock). NaN fields with < 2 samples."""
    t = np.sort(np.asarray(t_s, dtype=np.float64))
    d = np.diff(t)
    if d.size == 0:
        nan = float("nan")
        return IntervalStats(message, clock, int(t.size), nan, nan, nan, nan, nan)
    mean = float(d.mean())
    return IntervalStats(
        message=message,
        clock=clock,
        n=int(t.size),
        median_s=quantile(d, 0.5),
        mean_s=mean,
        p95_s=quantile(d, 0.95),
        max_s=float(d.max()),
        hz=float(1.0 / mean) if mean > 0 else float("nan"),
    )
