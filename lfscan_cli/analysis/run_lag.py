"""The lag of a flight: one computation for `lfscan latency RUN` and for the run's summary.json.

A flight run folder (flight.tlog + events.jsonl) has one follower lag: the one `latency_from_logs`
computes over the mission (take-off and return excluded) with the default `LatencyConfig`, the same
settings `lfscan latency RUN` uses when given no options. `lfscan fly` writes this into summary.json,
so the two can no longer disagree.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lfscan_cli.analysis.latency import LatencyResult, latency_from_logs
from lfscan_cli.errors import LfscanError


def run_lag(
    run_dir: str | Path, *, leader_sysid: int | None = None, follower_sysid: int | None = None
) -> LatencyResult:
    """The follower lag of a flight run folder, exactly as `lfscan latency RUN` reports it.

    Mission only (when events.jsonl has mission_start/mission_end), default LatencyConfig and
    PropagationConfig. The system ids default to the run's (its events name them). Raises an
    LfscanError (AnalysisError, LogError...) when the run holds no lag to measure.
    """
    return latency_from_logs(
        [Path(run_dir)], leader_sysid=leader_sysid, follower_sysid=follower_sysid, mission_only=True
    )


def lag_summary(res: LatencyResult) -> dict[str, Any]:
    """The summary.json view of a lag: `latency_s` and `ci95_s` are numbers only for a confident lag.

    A flat MAE curve (no following visible), a minimum on the edge of the sweep, or an estimate the
    data cannot support (see `LatencyResult.verdict`) gives `latency_s` None; the raw minimum stays
    in `estimate_s` beside the verdict.
    """
    ok = bool(res.following)
    return {
        "latency_s": float(res.latency_s) if ok else None,
        "ci95_s": [float(x) for x in res.ci95_s] if ok else None,
        "estimate_s": float(res.latency_s),
        "verdict": res.verdict,
        "following": ok,
        "flat": bool(res.flat),
        "edge": bool(res.edge),
        "window_unix_s": list(res.window_unix_s) if res.window_unix_s is not None else None,
        "compared_s": float(res.compared_s),
        "propagation_s": (res.propagation or {}).get("propagation_s"),
        "warnings": list(res.warnings),
        "method": "lfscan latency RUN (mission only, default LatencyConfig)",
    }


def run_lag_summary(
    run_dir: str | Path, *, leader_sysid: int | None = None, follower_sysid: int | None = None
) -> dict[str, Any]:
    """`lag_summary(run_lag(...))`, or `{"latency_s": None, "why": "..."}` when there is no lag to measure.

    Never raises an LfscanError: a flight's summary is written whatever its logs allow.
    """
    try:
        return lag_summary(run_lag(run_dir, leader_sysid=leader_sysid, follower_sysid=follower_sysid))
    except LfscanError as e:
        return {"latency_s": None, "why": str(e)}
