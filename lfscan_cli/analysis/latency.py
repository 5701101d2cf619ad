"""Follower lag from the two vehicles' speeds: the paper's shift sweep, refined and with a confidence interval.

Method (Kathrein et al., ICINCO 2025), every number a `LatencyConfig` field:

1. speed = norm of the NED velocity vector (3D; `horizontal_only` uses north/east only);
2. both speeds are cubic-spline resampled every `resample_dt_s` (20 ms) on their common time span;
3. the follower's speed is shifted by 0..`max_shift_s` (3 s) in `shift_step_s` (5 ms) steps; for each
   shift s the mean absolute difference MAE(s) = mean_t |v_leader(t) - v_follower(t + s)| is taken
   over the same leader samples for every shift (those with t + max_shift inside the span);
4. the shift at the minimum of MAE is the latency.

Beyond the paper: a parabolic sub-step refinement at the minimum, a 95 % confidence interval from a
block bootstrap over time blocks of `bootstrap_block_s` (the MAE curve is recomputed from resampled
blocks and its minimum taken again), and two flags: `edge` when the minimum sits on the first or last
shift of the sweep, and `flat` when the curve shows no following: the minimum is shallow relative to
the curve (`depth < flat_depth_min`, depth = 1 - MAE_min / median MAE), the best match still
differs more than the speeds vary (`nmae > flat_nmae_max`, nmae = MAE_min / mean |v_leader -
mean(v_leader)|), or the minimum wanders under resampling (bootstrap interval wider than
`flat_ci_width_max_s`). `following` is true only for a result that is neither flat nor on the edge. Spans where either vehicle has no sample for more than `max_gap_s` are left out.

The sweep is vectorised: the follower is resampled once on a fine grid of `shift_step_s`, and each
block of leader samples is compared with a strided sliding-window view of it for all shifts at once.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from lfscan_cli.analysis.intervals import quantile
from lfscan_cli.analysis.spline import NaturalCubicSpline
from lfscan_cli.errors import AnalysisError, ConfigError, LogError

if TYPE_CHECKING:
    from lfscan_cli.analysis.propagation import PropagationConfig


MIN_CONFIDENT_BLOCKS = 4
"""A lag is 'ok' only when the compared span holds at least this many bootstrap blocks (20 s at the
default 5 s blocks): over fewer, one manoeuvre (a take-off on one command) decides the minimum and
the interval is a resampling of two or three numbers."""
MAX_GRID_POINTS = 5_000_000
"""Largest resampling grid (28 h at 20 ms): bounds memory whatever the stamps claim."""
GRID_POINTS_PER_SAMPLE = 100
"""The grid may hold at most this many points per velocity sample in the compared span: a span
longer than the samples can fill (a damaged stamp days away) is refused, not allocated."""

MAX_BOOTSTRAP = 100_000
"""Upper bound of `LatencyConfig.bootstrap_n` (replicates are drawn in chunks; this bounds the time)."""
_BOOTSTRAP_CHUNK = 500


@dataclass
class LatencyConfig:
    """Settings of the latency estimate (all times in seconds)."""

    resample_dt_s: float = 0.02
    """Spacing of the cubic-spline resampling grid (the paper: 20 ms)."""
    min_shift_s: float = 0.0
    """First follower shift of the sweep (negative values test for a follower ahead of the leader)."""
    max_shift_s: float = 3.0
    """Last follower shift of the sweep (the paper: 3 s)."""
    shift_step_s: float = 0.005
    """Step of the shift sweep (the paper: 5 ms)."""
    refine: bool = True
    """Refine the minimum between sweep steps with a parabola through its neighbours."""
    horizontal_only: bool = False
    """Speed from north/east velocity only (default: 3D norm including the vertical)."""
    max_gap_s: float = 1.0
    """Leave out times where a vehicle has no velocity sample for longer than this."""
    min_compare_s: float = 5.0
    """Least time span compared at every shift; shorter overlaps are an error."""
    bootstrap_n: int = 400
    """Bootstrap replicates for the confidence interval (0 disables it)."""
    bootstrap_block_s: float = 5.0
    """Length of the time blocks the bootstrap resamples (keeps autocorrelation inside a block)."""
    bootstrap_seed: int = 0
    """Seed of the bootstrap's random generator (results are reproducible)."""
    flat_depth_min: float = 0.2
    """Flag 'flat' when 1 - MAE_min / median(MAE) is below this."""
    flat_nmae_max: float = 1.0
    """Flag 'flat' when MAE_min / mean absolute deviation of the leader's speed is above this."""
    flat_ci_width_max_s: float = 0.5
    """Flag 'flat' when the bootstrap 95 % interval is wider than this (the minimum is not stable)."""

    def validate(self) -> None:
        for name, value in asdict(self).items():
            # NaN slips through every comparison below, and reaches int() or a seed as a crash.
            if isinstance(value, float) and not np.isfinite(value):
                raise ConfigError(f"{name} must be a finite number, got {value!r}")
        if self.resample_dt_s <= 0 or self.shift_step_s <= 0:
            raise ConfigError("resample_dt_s and shift_step_s must be > 0")
        if self.max_shift_s <= self.min_shift_s:
            raise ConfigError("max_shift_s must be greater than min_shift_s")
        if (self.max_shift_s - self.min_shift_s) / self.shift_step_s > 200_000:
            raise ConfigError("the shift sweep has more than 200000 steps; use a larger shift_step_s")
        if self.bootstrap_n < 0 or self.bootstrap_block_s <= 0:
            raise ConfigError("bootstrap_n must be >= 0 and bootstrap_block_s > 0")
        if self.bootstrap_n > MAX_BOOTSTRAP:
            raise ConfigError(f"bootstrap_n must be at most {MAX_BOOTSTRAP}, got {self.bootstrap_n}")
        if self.bootstrap_seed < 0:
            raise ConfigError(f"bootstrap_seed must be >= 0, got {self.bootstrap_seed}")
        if self.resample_dt_s > self.min_compare_s / 10:
            # Fewer than ten samples over the least compared span is no speed curve to match.
            raise ConfigError(
                f"resample_dt_s {self.resample_dt_s:g} s is too coarse: at most min_compare_s / 10 "
                f"= {self.min_compare_s / 10:g} s"
            )
        if self.max_gap_s <= 0 or self.min_compare_s <= 0:
            raise ConfigError("max_gap_s and min_compare_s must be > 0")


@dataclass
class LatencyResult:
    """Outcome of the sweep. Times in seconds, speeds and MAE in m/s."""

    latency_s: float
    """Estimated follower lag (refined when config.refine)."""
    latency_grid_s: float
    """Shift of the sweep step with the smallest MAE."""
    mae_at_min: float
    mae_at_zero: float
    """MAE at shift 0 (or at the sweep's first shift when it does not contain 0)."""
    ci95_s: tuple[float, float]
    """95 % block-bootstrap interval of the latency (NaN when the bootstrap is off or impossible)."""
    flat: bool
    """The MAE curve shows no clear minimum: the log does not show the follower following."""
    edge: bool
    """The minimum is on the first or last shift of the sweep (the true lag may lie outside it)."""
    following: bool
    """A confident lag: neither flat, nor on the edge of the sweep, nor `weak`."""
    depth: float
    nmae: float
    overlap_s: float
    compared_s: float
    """Time span of leader samples compared at every shift."""
    shifts_s: np.ndarray
    mae: np.ndarray
    config: LatencyConfig
    n_blocks: int = 0
    """Bootstrap blocks of `config.bootstrap_block_s` in the compared span."""
    sample_interval_s: float = float("nan")
    """The coarser of the two vehicles' median sample intervals (seconds)."""
    weak: str | None = None
    """Why the data cannot support a confident lag (too short a comparison, a lag below the sample
    interval), or None."""
    clocks: str | None = None
    """Why the two logs' clocks cannot be compared (per-instance SITL GPS time), or None."""
    leader_sysid: int | None = None
    follower_sysid: int | None = None
    leader: dict[str, Any] = field(default_factory=dict)
    follower: dict[str, Any] = field(default_factory=dict)
    update_interval_s: dict[str, Any] = field(default_factory=dict)
    """Per vehicle ('leader', 'follower'): message, clock, n, median_s, mean_s, p95_s, max_s, hz."""
    propagation: dict[str, Any] | None = None
    composition: list[dict[str, Any]] | None = None
    window_unix_s: tuple[float, float] | None = None
    """The compared time window (a flight run's mission), UNIX s; None when the whole logs were used."""
    warnings: list[str] = field(default_factory=list)
    # The resampled speeds, kept for the figures (not in to_dict).
    grid_t_s: np.ndarray | None = None
    leader_speed_grid: np.ndarray | None = None
    follower_t_s: np.ndarray | None = None
    follower_speed: np.ndarray | None = None
    leader_t_s: np.ndarray | None = None
    leader_speed: np.ndarray | None = None

    @property
    def verdict(self) -> str:
        if self.clocks:
            return f"clocks not comparable: {self.clocks}"
        if self.flat:
            return "no following visible: the MAE curve has no clear minimum"
        if self.edge and self.latency_grid_s <= max(0.0, self.config.min_shift_s):
            return (
                "no lag visible: the best match is at the first shift (the follower is not behind the leader)"
            )
        if self.edge:
            return "the minimum is at the end of the sweep: the lag may be longer (raise --max-shift)"
        if self.weak:
            return f"not confident: {self.weak}"
        return "ok"

    def to_dict(self) -> dict[str, Any]:
        return {
            "latency_s": self.latency_s,
            "latency_grid_s": self.latency_grid_s,
            "mae_at_min": self.mae_at_min,
            "mae_at_zero": self.mae_at_zero,
            "ci95_s": list(self.ci95_s),
            "flat": self.flat,
            "edge": self.edge,
            "following": self.following,
            "verdict": self.verdict,
            "depth": self.depth,
            "nmae": self.nmae,
            "overlap_s": self.overlap_s,
            "compared_s": self.compared_s,
            "n_blocks": self.n_blocks,
            "sample_interval_s": self.sample_interval_s,
            "weak": self.weak,
            "clocks": self.clocks,
            "leader_sysid": self.leader_sysid,
            "follower_sysid": self.follower_sysid,
            "leader": self.leader,
            "follower": self.follower,
            "update_interval_s": self.update_interval_s,
            "propagation": self.propagation,
            "composition": self.composition,
            "window_unix_s": list(self.window_unix_s) if self.window_unix_s is not None else None,
            "warnings": self.warnings,
            "config": asdict(self.config),
            "shifts_s": np.round(self.shifts_s, 9).tolist(),
            "mae": self.mae.tolist(),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=True)


def _clean(t: np.ndarray, v: np.ndarray, who: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if t.size != v.size:
        raise AnalysisError(f"{who}: {t.size} times but {v.size} speeds")
    ok = np.isfinite(t) & np.isfinite(v)
    t, v = t[ok], v[ok]
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    # Equal stamps (bursty arrival) would break the spline: average them into one sample.
    if t.size and (np.diff(t) == 0).any():
        ut, inv = np.unique(t, return_inverse=True)
        v = np.bincount(inv, weights=v) / np.bincount(inv)
        t = ut
    if t.size < 4:
        raise AnalysisError(f"{who} has {t.size} velocity samples; at least 4 are needed")
    return t, v


def _span(t0: float, t1: float) -> str:
    """A time span for a message: UTC for UNIX times, seconds for boot clocks."""
    if t0 > 1e8:
        from datetime import UTC, datetime

        a = datetime.fromtimestamp(t0, tz=UTC)
        b = datetime.fromtimestamp(t1, tz=UTC)
        return (
            f"{a:%Y-%m-%d %H:%M:%S}..{b:%H:%M:%S} UTC"
            if a.date() == b.date()
            else f"{a:%Y-%m-%d %H:%M:%S}..{b:%Y-%m-%d %H:%M:%S} UTC"
        )
    return f"{t0:.3f}..{t1:.3f} s"


def _spline(t: np.ndarray, v: np.ndarray) -> NaturalCubicSpline:
    return NaturalCubicSpline(t, v)


def _coverage(t: np.ndarray, query: np.ndarray, max_gap_s: float) -> np.ndarray:
    """True where `query` lies between two samples less than max_gap_s apart."""
    i = np.searchsorted(t, query, side="right")
    inside = (i > 0) & (i < t.size)
    ic = np.clip(i, 1, t.size - 1)
    gap = t[ic] - t[ic - 1]
    exact_end = query == t[-1]
    return (inside & (gap <= max_gap_s)) | exact_end


def _parabola(m: np.ndarray, j: int) -> float:
    """Vertex offset (in steps, within +-0.5) of the parabola through m[j-1], m[j], m[j+1]."""
    if j <= 0 or j >= m.size - 1:
        return 0.0
    a, b, c = m[j - 1], m[j], m[j + 1]
    den = a - 2 * b + c
    if not np.isfinite(den) or den <= 0:
        return 0.0
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def estimate_latency(
    leader_t_s: np.ndarray,
    leader_speed_m_s: np.ndarray,
    follower_t_s: np.ndarray,
    follower_speed_m_s: np.ndarray,
    config: LatencyConfig | None = None,
) -> LatencyResult:
    """Lag of the follower behind the leader from their speed samples (times on one clock, seconds).

    A positive result means the follower's speed repeats the leader's that many seconds later.
    Raises AnalysisError when the series do not overlap long enough to compare.
    """
    cfg = config or LatencyConfig()
    cfg.validate()
    lt, lv = _clean(leader_t_s, leader_speed_m_s, "the leader")
    ft, fv = _clean(follower_t_s, follower_speed_m_s, "the follower")
    t0, t1 = max(lt[0], ft[0]), min(lt[-1], ft[-1])
    overlap = t1 - t0
    if overlap <= 0:
        raise AnalysisError(
            f"the leader ({_span(lt[0], lt[-1])}) and the follower ({_span(ft[0], ft[-1])}) do not overlap in time"
        )
    dt, step = cfg.resample_dt_s, cfg.shift_step_s
    n_shift = int(round((cfg.max_shift_s - cfg.min_shift_s) / step)) + 1
    shifts = cfg.min_shift_s + step * np.arange(n_shift)
    # Leader samples usable at every shift: t + min_shift >= t0 and t + max_shift <= t1.
    g0 = t0 - min(0.0, cfg.min_shift_s)
    g1 = t1 - max(0.0, shifts[-1])
    compared = g1 - g0
    if compared < cfg.min_compare_s:
        raise AnalysisError(
            f"the logs overlap {overlap:.2f} s; comparing shifts up to {cfg.max_shift_s:g} s needs at least "
            f"{cfg.min_compare_s + max(0.0, cfg.max_shift_s) - min(0.0, cfg.min_shift_s):.2f} s"
        )
    n = int(np.floor(compared / dt + 1e-9)) + 1
    held = int(((lt >= g0) & (lt <= g1)).sum() + ((ft >= g0) & (ft <= g1 + shifts[-1])).sum())
    if n > MAX_GRID_POINTS or n > GRID_POINTS_PER_SAMPLE * max(held, 1):
        raise AnalysisError(
            f"the compared span ({_span(g0, g1)}, {compared:.0f} s) holds only {held} velocity samples: "
            "the stamps claim far more time than the data fill (damaged stamps, or logs of different days)"
        )
    grid = g0 + dt * np.arange(n)
    sl, sf = _spline(lt, lv), _spline(ft, fv)
    L = sl(grid)
    wl = _coverage(lt, grid, cfg.max_gap_s) & np.isfinite(L)
    L = np.where(wl, L, 0.0)

    ratio = dt / step
    r = int(round(ratio))
    if abs(ratio - r) < 1e-9 and r >= 1:
        fine_t = g0 + cfg.min_shift_s + step * np.arange((n - 1) * r + n_shift)
        fine_t = np.minimum(fine_t, t1)  # float round-off at the very end
        F = sf(fine_t)
        wf = _coverage(ft, fine_t, cfg.max_gap_s) & np.isfinite(F)
        F = np.where(wf, F, 0.0).astype(np.float32)  # speeds need no more digits; the sweep is memory bound
        full_f = bool(wf.all())
        # Row k, column j = follower at grid[k] + shifts[j]: a strided view, no copy.
        FW = sliding_window_view(F, n_shift)[::r][:n]
        WW = sliding_window_view(wf, n_shift)[::r][:n]

        def follower_rows(a: int, z: int) -> tuple[np.ndarray, np.ndarray]:
            return FW[a:z], WW[a:z]
    else:
        # Steps that do not divide the grid: evaluate each shift directly, block by block (slower).
        full_f = False

        def follower_rows(a: int, z: int) -> tuple[np.ndarray, np.ndarray]:
            q = grid[a:z, None] + shifts[None, :]
            f = sf(q)
            w = _coverage(ft, q.reshape(-1), cfg.max_gap_s).reshape(q.shape) & np.isfinite(f)
            return np.where(w, f, 0.0).astype(np.float32), w

    block_rows = max(1, int(round(cfg.bootstrap_block_s / dt)))
    n_blocks = int(np.ceil(n / block_rows))
    S_num = np.zeros((n_blocks, n_shift))
    S_den = np.zeros((n_blocks, n_shift))
    L32 = L.astype(np.float32)
    full = bool(wl.all()) and full_f
    chunk_blocks = max(1, 400_000 // (block_rows * n_shift))
    for b0 in range(0, n_blocks, chunk_blocks):
        b1 = min(n_blocks, b0 + chunk_blocks)
        a, z = b0 * block_rows, min(n, b1 * block_rows)
        fw, ww = follower_rows(a, z)
        d = np.abs(fw - L32[a:z, None])
        starts = np.arange(0, z - a, block_rows)
        if full:
            S_num[b0:b1] = np.add.reduceat(d, starts, axis=0, dtype=np.float64)
            S_den[b0:b1] = np.diff(np.append(starts, z - a))[:, None]
        else:
            w = ww & wl[a:z, None]
            d *= w
            S_num[b0:b1] = np.add.reduceat(d, starts, axis=0, dtype=np.float64)
            S_den[b0:b1] = np.add.reduceat(w, starts, axis=0, dtype=np.float64)
    den = S_den.sum(axis=0)
    if (den == 0).all():
        raise AnalysisError("the leader's and follower's samples have gaps everywhere in their common span")
    with np.errstate(invalid="ignore", divide="ignore"):
        mae = S_num.sum(axis=0) / den
    if not np.isfinite(mae).any():
        raise AnalysisError("no shift of the sweep has samples of both vehicles to compare")
    j = int(np.argmin(np.where(np.isfinite(mae), mae, np.inf)))
    lat_grid = float(shifts[j])
    lat = lat_grid + (_parabola(mae, j) * step if cfg.refine else 0.0)
    mae_min = float(mae[j])
    j0 = int(np.argmin(np.abs(shifts)))
    finite = mae[np.isfinite(mae)]
    median = quantile(finite, 0.5)
    depth = 1.0 - mae_min / median if median > 0 else 0.0
    lw = L[wl]
    mad = float(np.mean(np.abs(lw - lw.mean()))) if lw.size else 0.0
    nmae = mae_min / mad if mad > 0 else float("inf")
    edge = bool(j == 0 or j == n_shift - 1)
    ci = _bootstrap(S_num, S_den, shifts, cfg) if cfg.bootstrap_n > 0 else (float("nan"), float("nan"))
    wide = bool(np.isfinite(ci[0]) and ci[1] - ci[0] > cfg.flat_ci_width_max_s)
    flat = bool(depth < cfg.flat_depth_min or nmae > cfg.flat_nmae_max or wide)
    warnings = []
    if n_blocks < 10 and cfg.bootstrap_n > 0:
        warnings.append(
            f"only {n_blocks} bootstrap blocks of {cfg.bootstrap_block_s:g} s: the interval is rough"
        )
    interval = max(_median_step(lt), _median_step(ft))
    weak = None
    if n_blocks < MIN_CONFIDENT_BLOCKS:
        weak = (
            f"only {compared:.1f} s compared ({n_blocks} blocks of {cfg.bootstrap_block_s:g} s; "
            f"at least {MIN_CONFIDENT_BLOCKS} are needed)"
        )
    elif np.isfinite(interval) and abs(lat) < interval:
        weak = (
            f"the lag ({abs(lat) * 1e3:.1f} ms) is shorter than the sample interval "
            f"({interval * 1e3:.0f} ms): the logs cannot resolve it"
        )
    return LatencyResult(
        latency_s=float(lat),
        latency_grid_s=lat_grid,
        mae_at_min=mae_min,
        mae_at_zero=float(mae[j0]),
        ci95_s=ci,
        flat=flat,
        edge=edge,
        following=not (flat or edge or weak),
        depth=float(depth),
        nmae=float(nmae),
        overlap_s=float(overlap),
        compared_s=float(compared),
        shifts_s=shifts,
        mae=mae,
        config=cfg,
        n_blocks=n_blocks,
        sample_interval_s=float(interval),
        weak=weak,
        warnings=warnings,
        grid_t_s=grid,
        leader_speed_grid=np.where(wl, L, np.nan),
        follower_t_s=ft,
        follower_speed=fv,
        leader_t_s=lt,
        leader_speed=lv,
    )


def _median_step(t: np.ndarray) -> float:
    """Median spacing of sorted sample times (NaN for fewer than two)."""
    if t.size < 2:
        return float("nan")
    return quantile(np.diff(t), 0.5)


def _bootstrap(
    S_num: np.ndarray, S_den: np.ndarray, shifts: np.ndarray, cfg: LatencyConfig
) -> tuple[float, float]:
    n_blocks = S_num.shape[0]
    if n_blocks < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(cfg.bootstrap_seed)
    p = np.full(n_blocks, 1.0 / n_blocks)
    est = np.empty(cfg.bootstrap_n)
    # In chunks, so that memory stays (chunk x shifts) whatever the number of replicates.
    for r0 in range(0, cfg.bootstrap_n, _BOOTSTRAP_CHUNK):
        r1 = min(cfg.bootstrap_n, r0 + _BOOTSTRAP_CHUNK)
        counts = rng.multinomial(n_blocks, p, size=r1 - r0).astype(np.float64)
        est[r0:r1] = _bootstrap_minima(counts @ S_num, counts @ S_den, shifts, cfg)
    return quantile(est, 0.025), quantile(est, 0.975)


def _bootstrap_minima(num: np.ndarray, den: np.ndarray, shifts: np.ndarray, cfg: LatencyConfig) -> np.ndarray:
    """The (refined) shift of the MAE minimum of each bootstrap replicate (rows of num / den)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        m = num / den
    m = np.where(np.isfinite(m), m, np.inf)
    js = np.argmin(m, axis=1)
    est = shifts[js].astype(np.float64)
    if cfg.refine:
        step = cfg.shift_step_s
        inner = (js > 0) & (js < shifts.size - 1)
        rows = np.flatnonzero(inner)
        a = m[rows, js[rows] - 1]
        b = m[rows, js[rows]]
        c = m[rows, js[rows] + 1]
        d = a - 2 * b + c
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where((d > 0) & np.isfinite(d), 0.5 * (a - c) / d, 0.0)
        est[rows] += np.clip(off, -0.5, 0.5) * step
    return est


def latency_from_logs(
    paths: list[Path],
    *,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
    source: str | None = None,
    config: LatencyConfig | None = None,
    events: Path | None = None,
    propagation_config: PropagationConfig | None = None,
    mission_only: bool = True,
    offset_s: float | None = None,
    clock_tlog: Path | None = None,
) -> LatencyResult:
    """Follower lag from logs: one tlog with both vehicles, two logs (leader first) or a flight run folder.

    A run folder (holding flight.tlog) also yields the command propagation and the lag composition
    from its events.jsonl. With `mission_only` (default) and `mission_start` / `mission_end` events,
    only the mission is compared, as `lfscan fly` does for its summary: take-off, the staggered
    return and the landing are not formation flight and would blur the estimate. `source` is 'gpi', 'lpn' or 'xkf1' (or 'LEADER,FOLLOWER', e.g. 'xkf1,gpi');
    None picks per log: xkf1 for .bin, gpi for tlogs (lpn when a tlog has no GLOBAL_POSITION_INT).

    Two logs whose clocks only look comparable (ArduPilot SITL's GPS time is per instance) give a
    result whose verdict says so (`clocks`), unless aligned: `clock_tlog` (a tlog of the same flight)
    puts each DataFlash series on the tlog's clock through both vehicles' boot times; `offset_s` is
    added to the follower's times (its clock runs that much behind the leader's).
    """
    from lfscan_cli.analysis.pair import load_pair

    cfg = config or LatencyConfig()
    cfg.validate()
    if propagation_config is not None:
        propagation_config.validate()
    if events is not None and not Path(events).is_file():
        raise LogError(f"events file not found: {events}")
    pair = load_pair(
        [Path(p) for p in paths], leader_sysid=leader_sysid, follower_sysid=follower_sysid, source=source
    )
    if events is None and pair.events_path is not None:
        events = pair.events_path
    lead, foll = pair.leader, pair.follower
    lead, foll, clocks, clock_notes = _align_clocks(lead, foll, offset_s, clock_tlog)
    window = mission_window(events) if (mission_only and events is not None) else None
    if window is not None:
        lead, foll = _in_window(lead, window), _in_window(foll, window)
    res = estimate_latency(
        lead.t_s,
        lead.speed_m_s(cfg.horizontal_only),
        foll.t_s,
        foll.speed_m_s(cfg.horizontal_only),
        cfg,
    )
    res.leader_sysid, res.follower_sysid = lead.sysid, foll.sysid
    for key, v in (("leader", lead), ("follower", foll)):
        info = {
            "path": str(v.path),
            "sysid": v.sysid,
            "source": v.source,
            "message": v.message,
            "clock": v.clock,
            "vehicle": v.vehicle,
            "samples": int(v.t_s.size),
            "t_first_s": float(v.t_s.min()),
            "t_last_s": float(v.t_s.max()),
        }
        getattr(res, key).update(info)
        res.update_interval_s[key] = v.interval.to_dict()
    res.window_unix_s = window
    res.clocks = clocks
    res.following = res.following and clocks is None
    res.warnings = list(dict.fromkeys(pair.warnings + clock_notes + res.warnings))
    if events is not None and Path(events).exists():
        from lfscan_cli.analysis.propagation import compose, propagation_from_events

        prop = propagation_from_events(Path(events), lead, foll, propagation_config)
        res.propagation = prop.to_dict()
        res.composition = compose(res.latency_s, prop.propagation_s, lead.interval.median_s)
        res.warnings += prop.warnings
    return res


def _align_clocks(lead: Any, foll: Any, offset_s: float | None, clock_tlog: Path | None):
    """(leader, follower, why the clocks cannot be compared or None, notes) after any alignment."""
    import dataclasses

    from lfscan_cli.analysis.clocks import boot_offsets_from_tlog, sitl_clock_note

    notes: list[str] = []
    clocks = None
    if offset_s is not None and not np.isfinite(offset_s):
        raise ConfigError(f"offset_s must be a finite number of seconds, got {offset_s!r}")
    if clock_tlog is not None:
        bins = [v for v in (lead, foll) if v.unix_offset_s is not None]
        if not bins:
            raise ConfigError("--clock-tlog aligns DataFlash logs; these logs are tlogs already on one clock")
        missing = [v.path.name for v in bins if v.sysid is None]
        if missing:
            raise AnalysisError(
                f"{', '.join(missing)}: no SYSID_THISMAV/MAV_SYSID to find it in {clock_tlog}"
            )
        offs = boot_offsets_from_tlog(Path(clock_tlog), sorted({v.sysid for v in bins}))
        moved = []
        for v in bins:
            shift = offs[v.sysid] - v.unix_offset_s
            moved.append((v, shift))
        out = []
        for v in (lead, foll):
            shift = next((sh for w, sh in moved if w is v), 0.0)
            out.append(dataclasses.replace(v, t_s=v.t_s + shift) if shift else v)
        lead, foll = out
        notes.append(
            "clocks aligned by "
            + Path(clock_tlog).name
            + ": "
            + ", ".join(f"{w.path.name} {sh:+.3f} s" for w, sh in moved)
        )
    elif lead.path != foll.path and (lead.sitl_clock or foll.sitl_clock) and offset_s is None:
        which = lead.path.name if lead.sitl_clock else foll.path.name
        clocks = sitl_clock_note(lead.path.name, foll.path.name, which)
    if offset_s:
        foll = dataclasses.replace(foll, t_s=foll.t_s + offset_s)
        notes.append(f"follower times moved by {offset_s:+.3f} s (--offset-s)")
    return lead, foll, clocks, notes


def mission_window(events: Path) -> tuple[float, float] | None:
    """(first mission_start, last mission_end) UNIX s of a flight's events.jsonl, or None without both."""
    from lfscan_cli.logs.events import read_events

    t0 = t1 = None
    for e in read_events(Path(events)):
        t = e.get("t_unix_s")
        if not isinstance(t, int | float):
            continue
        if e.get("kind") == "mission_start" and t0 is None:
            t0 = float(t)
        elif e.get("kind") == "mission_end":
            t1 = float(t)
    return (t0, t1) if t0 is not None and t1 is not None and t1 > t0 else None


def _in_window(v: Any, window: tuple[float, float]) -> Any:
    """A VehicleSeries cut to the samples inside `window` (its update-interval stats stay whole-log)."""
    import dataclasses

    m = (v.t_s >= window[0]) & (v.t_s <= window[1])
    return dataclasses.replace(
        v,
        t_s=v.t_s[m],
        vel_ned_m_s=v.vel_ned_m_s[m],
        pos_lla=v.pos_lla[m] if v.pos_lla is not None else None,
    )
