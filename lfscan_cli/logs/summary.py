"""What a log holds: format, vehicles, time span, message types with counts and rates, damage."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.logs.dataflash import read_bin
from lfscan_cli.logs.formats import autopilot_name, firmware_banner, log_format, mav_type_name, vehicle_kind
from lfscan_cli.logs.tlog import read_tlog


@dataclass
class MessageCount:
    sysid: int | None
    name: str
    count: int
    rate_hz: float
    """(count - 1) / (last - first) seconds of that type; NaN for a single message or a burst
    (all of them within `MIN_RATE_SPAN_S`, e.g. FMT/UNIT records at start-up: no rate to speak of)."""
    instances: int = 1
    """DataFlash: distinct values of the instance column (C of XKF*, I of GPS/IMU/BARO...); the rate
    of each instance is rate_hz / instances (XKF1 of two EKF cores at 10 Hz each logs 20 Hz)."""


@dataclass
class Vehicle:
    sysid: int | None
    type: str | None
    """From HEARTBEAT.type (tlog), e.g. 'quadrotor'."""
    autopilot: str | None
    firmware: str | None
    """Firmware banner from STATUSTEXT (tlog) or MSG (DataFlash), e.g. 'ArduCopter V4.5.7 (2a3dc4b7)'."""


@dataclass
class LogSummary:
    path: Path
    format: str
    """'tlog' or 'bin'."""
    size_bytes: int
    clock: str
    """'unix' (tlog stamps), 'gps' (DataFlash boot time aligned to UNIX by GPS), 'boot' (no UNIX time)."""
    t_first_s: float
    t_last_s: float
    duration_s: float
    vehicles: list[Vehicle]
    messages: list[MessageCount]
    damage: dict[str, int]
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        d["start_utc"] = _iso(self.t_first_s) if self.clock != "boot" else None
        d["end_utc"] = _iso(self.t_last_s) if self.clock != "boot" else None
        return d


def _iso(t: float) -> str | None:
    try:
        return datetime.fromtimestamp(t, tz=UTC).isoformat(timespec="milliseconds")
    except (OverflowError, OSError, ValueError):
        return None


MIN_RATE_SPAN_S = 1.0
"""A message type seen over less time than this gets no rate (NaN): a start-up burst, not a stream."""


def _rate(n: int, t0: float, t1: float) -> float:
    return float((n - 1) / (t1 - t0)) if n > 1 and t1 - t0 >= MIN_RATE_SPAN_S else float("nan")


def _instances(cols: dict[str, np.ndarray] | None) -> int:
    """Distinct instance numbers of a DataFlash series (its C or I column), 1 without one."""
    if not cols:
        return 1
    for key in ("C", "I"):
        v = cols.get(key)
        if v is not None and v.dtype.kind in "iu" and v.size:
            return max(1, int(np.unique(v).size))
    return 1


def summarize_log(path: str | Path) -> LogSummary:
    """Summary of one tlog or DataFlash log (format detected from the content)."""
    path = Path(path)
    fmt = log_format(path)
    size = path.stat().st_size
    if fmt == "tlog":
        d = read_tlog(path, types={"HEARTBEAT", "STATUSTEXT"}, verify="all")
        msgs = [
            MessageCount(sid, name, n, _rate(n, *d.first_last_unix_s[(sid, name)]))
            for (sid, name), n in sorted(d.counts.items())
        ]
        vehicles = []
        for sid in d.sysids:
            hb = d.get(sid, "HEARTBEAT")
            typ = ap = None
            if hb is not None and hb["type"].size:
                typ = mav_type_name(int(np.bincount(hb["type"]).argmax()))
                a = int(np.bincount(hb["autopilot"]).argmax())
                ap = autopilot_name(a)
            st = d.get(sid, "STATUSTEXT")
            texts = (
                [t.split(b"\0", 1)[0].decode("latin-1") for t in st["text"].tolist()]
                if st is not None
                else []
            )
            vehicles.append(Vehicle(sid, typ, ap, firmware_banner(texts)))
        s = d.stats
        damage = {
            "damaged_bytes": s.damaged_bytes,
            "unchained_bytes": s.unchained_bytes,
            "truncated_tail_bytes": s.truncated_tail_bytes,
            "crc_checked": s.crc_checked,
            "crc_errors": s.crc_errors,
            "stamp_outliers": s.stamp_outliers,
            "unverified_frames": s.unverified_frames,
            "unknown_msgids": s.unknown_msgids,
            "resyncs": s.resyncs,
            "time_jumps": s.time_jumps,
            "frames": s.frames,
            "mavlink1_frames": s.mavlink1_frames,
            "mavlink2_frames": s.mavlink2_frames,
        }
        t0, t1 = d.t_first_unix_s, d.t_last_unix_s
        return LogSummary(path, "tlog", size, "unix", t0, t1, t1 - t0, vehicles, msgs, damage, d.warnings)

    b = read_bin(path, types=None)
    fl = b.first_last_boot_s
    msgs = []
    for name, n in sorted(b.counts.items()):
        rate = _rate(n, *fl[name]) if name in fl else float("nan")
        msgs.append(MessageCount(b.sysid, name, n, rate, _instances(b.series.get(name))))
    off = b.unix_offset_s or 0.0
    if fl:
        t0 = min(v[0] for v in fl.values()) + off
        t1 = max(v[1] for v in fl.values()) + off
    else:
        t0 = t1 = float("nan")
    bs = b.stats
    damage = {
        "damaged_bytes": bs.damaged_bytes,
        "truncated_tail_bytes": bs.truncated_tail_bytes,
        "damaged_records": bs.damaged_records,
        "unknown_types": bs.unknown_types,
        "time_jumps": bs.time_jumps,
        "stamp_outliers": bs.stamp_outliers,
        "records": bs.records,
    }
    kind = vehicle_kind(b.vehicle)
    vehicle = Vehicle(b.sysid, kind, "ArduPilot" if b.vehicle else None, b.vehicle)
    warnings = list(b.warnings)
    if b.sitl and b.time_source == "gps":
        warnings.append(
            f"{path.name} is an ArduPilot SITL log: its GPS time is per instance, not comparable with "
            "another log's clock (lfscan latency --clock-tlog aligns them)"
        )
    return LogSummary(path, "bin", size, b.time_source, t0, t1, t1 - t0, [vehicle], msgs, damage, warnings)
