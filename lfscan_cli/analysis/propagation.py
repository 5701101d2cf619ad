"""Command propagation of a flight run: leader position sampled -> follower command sent -> follower acts.

Input: the run's `events.jsonl` (one JSON object per line) and the vehicles' velocity series from its
`flight.tlog`. Events used:

- `{"kind": "leader_target", "t_unix_s", "sysid", "step", "action", "north_m", "east_m", "down_m", ...}`
- `{"kind": "follower_target", "t_unix_s" (send time), "sysid", "leader_sample_t_unix_s" (receive time
  of the leader telemetry the command was computed from), "north_m", "east_m", "down_m", ...}`

The propagation is split where the logs can see it:

    sample_to_send   = follower command send time - leader sample time (exact, from the events: the
                       follower loop's wait for its next tick plus its own computing time)
    command_to_act   = vehicle's velocity onset - command send time, measured on step-like commands,
                       where the onset is sharp: follower commands whose target jumps by more than
                       `jump_m` (orbit moves); without such jumps, the leader's step commands
                       (leader_target events) stand in (`command_to_act.source` says which). The onset
                       is seen through the vehicle's telemetry, so the downlink delay is included.
    propagation_s    = median sample_to_send + median command_to_act

Also per leader step (informational): the first follower command whose target moved more than
`target_change_m`, and when the follower's velocity toward it first rose `act_speed_m_s`
(`follower_visible_reaction`). That reaction to a smoothly accelerating leader is ramp-like, so it
includes part of the follower's own dynamics and is not used for propagation_s.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.analysis.intervals import quantile
from lfscan_cli.analysis.series import VehicleSeries
from lfscan_cli.errors import ConfigError
from lfscan_cli.logs.events import read_events


@dataclass
class PropagationConfig:
    """Thresholds of the propagation analysis (metres, m/s, seconds)."""

    target_change_m: float = 0.15
    """A follower target counts as moved once it is this far from the step's starting target."""
    act_speed_m_s: float = 0.15
    """A vehicle acts once its velocity toward its target rose this much above its baseline."""
    jump_m: float = 1.0
    """A follower command whose target moved this far from the previous one is a step-like command."""
    baseline_s: float = 0.5
    """Window before the command over which the follower's baseline velocity is averaged."""
    max_react_s: float = 2.0
    """A follower that has not acted this long after the command is not counted for that step."""

    def validate(self) -> None:
        for name, value in asdict(self).items():
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value!r}")


def _stats(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        nan = float("nan")
        return {"median_s": nan, "mean_s": nan, "p95_s": nan, "n": 0}
    return {
        "median_s": quantile(x, 0.5),
        "mean_s": float(np.mean(x)),
        "p95_s": quantile(x, 0.95),
        "n": int(x.size),
    }


@dataclass
class PropagationResult:
    """Propagation delays of a run (seconds)."""

    propagation_s: float
    """median sample_to_send + median command_to_act (NaN when either is unknown)."""
    sample_to_send: dict[str, float]
    """Over every follower command: send time - leader sample time (median_s, mean_s, p95_s, n)."""
    command_to_act: dict[str, Any]
    """Velocity onset - send time over step-like commands; `source` names which commands were used."""
    follower_visible_reaction: dict[str, float]
    """Per leader step: first visible follower reaction after the first moved command (informational)."""
    leader_reaction: dict[str, float]
    """Over the leader steps: leader velocity onset - leader_target event time."""
    command_rate_hz: float
    steps_total: int
    steps_measured: int
    follower_jumps: int
    steps: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _ned(e: dict[str, Any]) -> np.ndarray | None:
    p = np.array([_float(e.get("north_m")), _float(e.get("east_m")), _float(e.get("down_m"))])
    return p if np.isfinite(p).all() else None


def _float(v: Any) -> float:
    """An event field as a number; NaN for anything else (a hand-edited or damaged events.jsonl)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return float("nan")
    try:
        return float(v)
    except OverflowError:  # an integer beyond float range
        return float("nan")


def _same_target(a: dict[str, Any], b: dict[str, Any]) -> bool:
    pa, pb = _ned(a), _ned(b)
    return pa is not None and pb is not None and bool(np.allclose(pa, pb, atol=1e-6))


def _onset(v: VehicleSeries, u: np.ndarray, t_from: float, cfg: PropagationConfig) -> float | None:
    """When the vehicle's velocity along unit vector u starts to rise after t_from (UNIX s), or None.

    The rise is detected where it exceeds `act_speed_m_s` above the mean before t_from; its start is
    extrapolated back along the slope of the next two samples (exact for a linear rise; a slower,
    ramp-like rise is reported later than it began, by up to about one telemetry interval).
    """
    t = v.t_s
    along = v.vel_ned_m_s @ u
    before = (t >= t_from - cfg.baseline_s) & (t <= t_from)
    if before.any():
        v0 = float(along[before].mean())
    else:
        k = int(np.searchsorted(t, t_from, side="right")) - 1
        if k < 0:
            return None
        v0 = float(along[k])
    i0 = int(np.searchsorted(t, t_from, side="right"))
    i1 = int(np.searchsorted(t, t_from + cfg.max_react_s, side="right"))
    dv = along[i0:i1] - v0
    above = np.flatnonzero(dv > cfg.act_speed_m_s)
    if above.size == 0:
        return None
    i = i0 + int(above[0])
    lo = max(t_from, float(t[i - 1])) if i > 0 else t_from
    d_i = along[i] - v0
    if i + 1 < t.size and t[i + 1] > t[i]:
        slope = (along[i + 1] - along[i]) / (t[i + 1] - t[i])
        if slope > 0:
            return float(np.clip(t[i] - d_i / slope, lo, t[i]))
    if i > 0 and t[i] > t[i - 1]:
        d_p = along[i - 1] - v0
        frac = (cfg.act_speed_m_s - d_p) / (d_i - d_p) if d_i != d_p else 1.0
        return float(np.clip(t[i - 1] + frac * (t[i] - t[i - 1]), lo, t[i]))
    return float(t[i])


def propagation_from_events(
    events_path: Path,
    leader: VehicleSeries,
    follower: VehicleSeries,
    config: PropagationConfig | None = None,
) -> PropagationResult:
    """Propagation delays of a flight run from its events and the two vehicles' velocity series."""
    cfg = config or PropagationConfig()
    cfg.validate()
    events = read_events(events_path)
    warnings: list[str] = list(events.warnings)
    lts_all = sorted(
        (e for e in events if e.get("kind") == "leader_target" and "t_unix_s" in e),
        key=lambda e: e["t_unix_s"],
    )
    # A mission re-sends a target the leader has not reached yet: only the first send is a step.
    lts: list[dict[str, Any]] = []
    for e in lts_all:
        if lts and e.get("step") == lts[-1].get("step") and _same_target(e, lts[-1]):
            continue
        lts.append(e)
    fts = sorted(
        (e for e in events if e.get("kind") == "follower_target" and "t_unix_s" in e),
        key=lambda e: e["t_unix_s"],
    )
    f_t = np.array([float(e["t_unix_s"]) for e in fts])
    f_sample = np.array([_float(e.get("leader_sample_t_unix_s")) for e in fts])
    f_pos = [_ned(e) for e in fts]
    s2s_all = (f_t - f_sample)[np.isfinite(f_sample)]
    rate = float((f_t.size - 1) / (f_t[-1] - f_t[0])) if f_t.size > 1 and f_t[-1] > f_t[0] else float("nan")
    if not fts:
        warnings.append(f"{events_path.name}: no follower_target events; no command propagation")
    if not lts:
        warnings.append(f"{events_path.name}: no leader_target events; no command propagation per step")

    steps: list[dict[str, Any]] = []
    for k, e in enumerate(lts):
        t_k = float(e["t_unix_s"])
        t_next = float(lts[k + 1]["t_unix_s"]) if k + 1 < len(lts) else np.inf
        row: dict[str, Any] = {
            "step": e.get("step", k),
            "action": e.get("action"),
            "t_leader_cmd_unix_s": t_k,
        }
        a = int(np.searchsorted(f_t, t_k, side="left"))
        b = int(np.searchsorted(f_t, t_next, side="left"))
        if b - a < 2:
            steps.append({**row, "measured": False, "reason": "fewer than 2 follower commands in the step"})
            continue
        p0 = f_pos[a - 1] if a > 0 and f_pos[a - 1] is not None else f_pos[a]
        p_end = f_pos[b - 1]
        if p0 is None or p_end is None or np.linalg.norm(p_end - p0) < cfg.target_change_m:
            steps.append({**row, "measured": False, "reason": "the follower target did not move"})
            continue
        u = (p_end - p0) / np.linalg.norm(p_end - p0)
        # The leader's own reaction: when its velocity along its step starts to rise.
        lp, lp_prev = _ned(e), _ned(lts[k - 1]) if k > 0 else None
        u_lead = u
        if lp is not None and lp_prev is not None and np.linalg.norm(lp - lp_prev) > 1e-6:
            u_lead = (lp - lp_prev) / np.linalg.norm(lp - lp_prev)
        lead_on = _onset(leader, u_lead, t_k, cfg)
        row["leader_reaction_s"] = None if lead_on is None else lead_on - t_k
        j = next(
            (
                i
                for i in range(a, b)
                if f_pos[i] is not None and np.linalg.norm(f_pos[i] - p0) > cfg.target_change_m
            ),
            None,
        )
        if j is None or not np.isfinite(f_sample[j]):
            steps.append(
                {**row, "measured": False, "reason": "no follower command carrying the leader's motion"}
            )
            continue
        on = _onset(follower, u, float(f_t[j]), cfg)
        if on is None:
            steps.append({**row, "measured": False, "reason": "the follower did not visibly act"})
            continue
        s2s = float(f_t[j] - f_sample[j])
        s2a = float(on - f_t[j])
        if lead_on is not None:
            row["leader_onset_to_follower_onset_s"] = float(on - lead_on)
        steps.append(
            {
                **row,
                "measured": True,
                "t_leader_sample_unix_s": float(f_sample[j]),
                "t_follower_cmd_unix_s": float(f_t[j]),
                "t_follower_act_unix_s": float(on),
                "sample_to_send_s": s2s,
                "send_to_act_s": s2a,
            }
        )
    measured = [s for s in steps if s.get("measured")]
    lead_react = np.array([s["leader_reaction_s"] for s in steps if s.get("leader_reaction_s") is not None])

    # Step-like follower commands: the target jumps (orbit moves), so the onset is sharp.
    jumps: list[float] = []
    for i in range(1, len(fts)):
        here, before = f_pos[i], f_pos[i - 1]
        if here is None or before is None:
            continue
        d = here - before
        if np.linalg.norm(d) < cfg.jump_m:
            continue
        on = _onset(follower, d / np.linalg.norm(d), float(f_t[i]), cfg)
        if on is not None:
            jumps.append(on - float(f_t[i]))
    if jumps:
        c2a: dict[str, Any] = {**_stats(np.array(jumps)), "source": "follower target jumps"}
    elif lead_react.size:
        c2a = {**_stats(lead_react), "source": "leader step commands (no follower target jumps in the run)"}
    else:
        c2a = {**_stats(np.zeros(0)), "source": "none"}
        if fts:
            warnings.append("no step-like command to time the command -> motion delay; propagation unknown")
    s2s_med = _stats(s2s_all)["median_s"]
    return PropagationResult(
        propagation_s=float(s2s_med + c2a["median_s"]),
        sample_to_send=_stats(s2s_all),
        command_to_act=c2a,
        follower_visible_reaction=_stats(np.array([s["send_to_act_s"] for s in measured])),
        leader_reaction=_stats(lead_react),
        command_rate_hz=rate,
        steps_total=len(lts),
        steps_measured=len(measured),
        follower_jumps=len(jumps),
        steps=steps,
        warnings=warnings,
    )


def compose(total_s: float, propagation_s: float, update_interval_s: float) -> list[dict[str, Any]]:
    """The lag composition: total, propagation, update interval and the unexplained remainder (s, share)."""
    parts = [
        ("total lag (speed-shift estimate)", total_s),
        ("command propagation", propagation_s),
        ("position update interval (leader, median)", update_interval_s),
    ]
    explained = (propagation_s if np.isfinite(propagation_s) else 0.0) + (
        update_interval_s if np.isfinite(update_interval_s) else 0.0
    )
    parts.append(("unexplained", total_s - explained))
    return [
        {
            "part": name,
            "seconds": float(v),
            "share": float(v / total_s) if total_s and np.isfinite(v) else float("nan"),
        }
        for name, v in parts
    ]
