"""Join a real sensor log (time, ppm*m) with the vehicles' positions from a flight's tlog -> beams.

Sensor log: CSV with a header naming at least `t_unix_s` (the sensor's clock, UNIX seconds) and
`ppm_m` (the path integral, ppm*m); other columns are ignored; rows with an empty or non-finite
reading (the laser lost its reflector) are dropped and counted.

Positions: GLOBAL_POSITION_INT of the leader and the follower (lat/lon degE7, alt mm AMSL), linearly
interpolated at each reading's time on the vehicles' clock, t_tlog = t_sensor + offset. Readings
outside the span both vehicles cover, or across a gap in either one's positions longer than
`max_gap_s`, are dropped.

Clock offset: given, or estimated. A reading of air at background is background_ppm * L, so the
sensor's series follows the beam length L(t) = |leader - follower|, which changes whenever the
follower lags behind a leader move. The estimate is the offset in [-max_offset_s, max_offset_s]
(step 0.05 s, then a parabolic refinement) that maximises the correlation between the readings and
L(t + offset); it is refused when L hardly varies or the best correlation is weak.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.errors import GasError
from lfscan_cli.gas.beamsfile import Beams


@dataclass
class SensorLog:
    t_unix_s: np.ndarray
    ppm_m: np.ndarray
    dropped: int


def read_sensor_log(path: str | Path) -> SensorLog:
    """The sensor CSV (see the module docstring); anything else is a GasError naming the problem."""
    p = Path(path)
    if not p.is_file():
        raise GasError(f"no such sensor log: {p}")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise GasError(f"{p} is not a sensor log (not UTF-8 text)") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise GasError(f"{p} is empty (a sensor log starts with a header naming t_unix_s and ppm_m)")
    header = [h.strip() for h in rows[0]]
    if "t_unix_s" not in header or "ppm_m" not in header:
        raise GasError(
            f"{p} is not a sensor log: its header must name t_unix_s and ppm_m, got {','.join(header)[:80]}"
        )
    it, iv = header.index("t_unix_s"), header.index("ppm_m")
    t, v = [], []
    dropped = 0
    for n, r in enumerate(rows[1:], start=2):
        if not r or not any(c.strip() for c in r):
            continue
        try:
            tt = float(r[it])
        except (ValueError, IndexError):
            if n == len(rows):  # a torn last line
                break
            raise GasError(
                f"{p} line {n}: t_unix_s must be a number, got {r[it] if it < len(r) else ''!r}"
            ) from None
        try:
            vv = float(r[iv])
        except (ValueError, IndexError):
            vv = math.nan
        if not math.isfinite(tt):
            raise GasError(f"{p} line {n}: t_unix_s must be finite")
        if not math.isfinite(vv) or vv < 0:
            dropped += 1
            continue
        t.append(tt)
        v.append(vv)
    if not t:
        raise GasError(f"{p} holds no readings")
    ta = np.asarray(t)
    order = np.argsort(ta, kind="stable")
    return SensorLog(ta[order], np.asarray(v)[order], dropped)


@dataclass
class Track:
    """One vehicle's positions from a tlog: times (UNIX s) and (lat_deg, lon_deg, alt_m AMSL)."""

    t_unix_s: np.ndarray
    lla: np.ndarray


def tracks_from_tlog(
    path: str | Path, leader_sysid: int | None, follower_sysid: int | None
) -> tuple[Track, Track, int, int]:
    """(leader, follower, leader_sysid, follower_sysid) from GLOBAL_POSITION_INT (two systems: lower leads)."""
    from lfscan_cli.logs.tlog import read_tlog

    data = read_tlog(path, types={"GLOBAL_POSITION_INT"})
    have = sorted(s for (s, name) in data.series if name == "GLOBAL_POSITION_INT")
    if leader_sysid is None or follower_sysid is None:
        if len(have) != 2:
            raise GasError(
                f"{path}: positions of {len(have)} systems ({', '.join(map(str, have)) or 'none'}); "
                "name the pair with --leader-sysid and --follower-sysid"
            )
        leader_sysid = leader_sysid if leader_sysid is not None else have[0]
        follower_sysid = (
            follower_sysid if follower_sysid is not None else next(s for s in have if s != leader_sysid)
        )
    out = []
    for sid in (leader_sysid, follower_sysid):
        s = data.get(sid, "GLOBAL_POSITION_INT")
        if s is None or len(s["time_unix_s"]) < 2:
            raise GasError(f"{path}: no positions (GLOBAL_POSITION_INT) of system {sid}")
        t = np.asarray(s["time_unix_s"], dtype=np.float64)
        lla = np.stack([s["lat"] * 1e-7, s["lon"] * 1e-7, s["alt"] * 1e-3], axis=1).astype(np.float64)
        order = np.argsort(t, kind="stable")
        t, lla = t[order], lla[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        out.append(Track(t[keep], lla[keep]))
    return out[0], out[1], int(leader_sysid), int(follower_sysid)


def _interp(track: Track, t: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    tt = track.t_unix_s
    ok = (t >= tt[0]) & (t <= tt[-1])
    j = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
    ok &= (tt[j] - tt[j - 1]) <= max_gap_s
    lla = np.stack([np.interp(t, tt, track.lla[:, k]) for k in range(3)], axis=1)
    return lla, ok


def _beam_length_m(leader_lla: np.ndarray, follower_lla: np.ndarray) -> np.ndarray:
    import pymap3d

    n, e, d = pymap3d.geodetic2ned(
        follower_lla[:, 0],
        follower_lla[:, 1],
        follower_lla[:, 2],
        leader_lla[:, 0],
        leader_lla[:, 1],
        leader_lla[:, 2],
    )
    return np.sqrt(np.asarray(n) ** 2 + np.asarray(e) ** 2 + np.asarray(d) ** 2)


def estimate_clock_offset(
    sensor: SensorLog, leader: Track, follower: Track, *, max_offset_s: float = 30.0, max_gap_s: float = 1.0
) -> tuple[float, float]:
    """(offset_s, correlation): t_tlog = t_sensor + offset_s maximising corr(ppm_m, L(t + offset))."""
    # Beam length on a fine common grid of the tlog, then looked up at shifted sensor times.
    t0 = max(leader.t_unix_s[0], follower.t_unix_s[0])
    t1 = min(leader.t_unix_s[-1], follower.t_unix_s[-1])
    if t1 - t0 < 10.0:
        raise GasError("the tlog's two tracks overlap for less than 10 s: nothing to align the sensor to")
    grid = np.arange(t0, t1, 0.05)
    la, ok1 = _interp(leader, grid, max_gap_s)
    fo, ok2 = _interp(follower, grid, max_gap_s)
    length = _beam_length_m(la, fo)
    valid = ok1 & ok2
    if np.std(length[valid]) < 0.3:
        raise GasError(
            f"the beam length hardly varies in this flight (std {np.std(length[valid]):.2f} m), so the sensor's "
            "clock cannot be aligned from the readings: give --clock-offset-s"
        )
    shifts = np.arange(-max_offset_s, max_offset_s + 1e-9, 0.05)
    corr = np.full(shifts.shape, -np.inf)
    for k, s in enumerate(shifts):
        ts = sensor.t_unix_s + s
        inside = (ts >= t0) & (ts <= t1)
        if inside.sum() < 50:
            continue
        idx = np.clip(((ts[inside] - t0) / 0.05).astype(np.int64), 0, len(grid) - 1)
        use = valid[idx]
        if use.sum() < 50:
            continue
        a = sensor.ppm_m[inside][use]
        b = length[idx][use]
        if np.std(a) == 0 or np.std(b) == 0:
            continue
        corr[k] = float(np.corrcoef(a, b)[0, 1])
    if not np.isfinite(corr).any():
        raise GasError(
            f"the sensor log and the tlog do not overlap within +-{max_offset_s:g} s: "
            "wrong files, or give --clock-offset-s (or a larger --max-offset-s)"
        )
    k = int(np.argmax(corr))
    best = float(corr[k])
    if best < 0.5:
        raise GasError(
            f"the sensor's clock offset is unclear (best correlation with the beam length {best:.2f} < 0.5): "
            "give --clock-offset-s"
        )
    off = float(shifts[k])
    if 0 < k < len(shifts) - 1 and np.isfinite(corr[k - 1]) and np.isfinite(corr[k + 1]):
        den = corr[k - 1] - 2 * corr[k] + corr[k + 1]
        if den < 0:
            off += 0.05 * 0.5 * (corr[k - 1] - corr[k + 1]) / den
    return off, best


@dataclass
class IngestResult:
    beams: Beams
    clock_offset_s: float
    offset_estimated: bool
    offset_correlation: float | None
    readings: int
    dropped_invalid: int
    dropped_outside: int
    leader_sysid: int
    follower_sysid: int


def ingest(
    sensor_path: str | Path,
    tlog_path: str | Path,
    *,
    clock_offset_s: float | None = None,
    max_offset_s: float = 30.0,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
    max_gap_s: float = 1.0,
) -> IngestResult:
    """Sensor readings + tlog positions -> Beams (see the module docstring)."""
    for name, v in (("clock offset", clock_offset_s), ("max offset", max_offset_s), ("max gap", max_gap_s)):
        if v is not None and not math.isfinite(v):
            raise GasError(f"the {name} must be a finite number of seconds")
    if max_offset_s <= 0 or max_gap_s <= 0:
        raise GasError("--max-offset-s and --max-gap-s must be > 0")
    sensor = read_sensor_log(sensor_path)
    leader, follower, ls, fs = tracks_from_tlog(tlog_path, leader_sysid, follower_sysid)
    corr = None
    estimated = clock_offset_s is None
    if clock_offset_s is None:
        clock_offset_s, corr = estimate_clock_offset(
            sensor, leader, follower, max_offset_s=max_offset_s, max_gap_s=max_gap_s
        )
    t = sensor.t_unix_s + clock_offset_s
    la, ok1 = _interp(leader, t, max_gap_s)
    fo, ok2 = _interp(follower, t, max_gap_s)
    ok = ok1 & ok2
    if not ok.any():
        raise GasError(
            f"no sensor reading falls inside the flight's positions (offset {clock_offset_s:+.2f} s): "
            "wrong files or wrong --clock-offset-s"
        )
    beams = Beams(t[ok], la[ok], fo[ok], sensor.ppm_m[ok])
    return IngestResult(
        beams=beams,
        clock_offset_s=float(clock_offset_s),
        offset_estimated=estimated,
        offset_correlation=corr,
        readings=int(len(sensor.t_unix_s)),
        dropped_invalid=sensor.dropped,
        dropped_outside=int((~ok).sum()),
        leader_sysid=ls,
        follower_sysid=fs,
    )
