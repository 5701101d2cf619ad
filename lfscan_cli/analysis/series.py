"""Velocity (and position) time series of one vehicle, taken from a tlog or a DataFlash log.

Sources (the `source` names of `lfscan latency --source`):

- `gpi`: GLOBAL_POSITION_INT vx/vy/vz (tlog; cm/s on the wire, returned in m/s, NED), time = tlog
  receive stamp (UNIX s). Also gives lat/lon/alt for the command-propagation analysis.
- `lpn`: LOCAL_POSITION_NED vx/vy/vz (tlog; m/s, NED), time = tlog receive stamp.
- `xkf1`: XKF1 VN/VE/VD of the primary EKF core (C == 0) (DataFlash; m/s, NED), time = GPS-derived
  UNIX seconds (boot seconds when the log has no GPS time). Falls back to NKF1, then EKF1 (ArduPilot
  3.2 and older, TimeMS-stamped) in older logs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfscan_cli.analysis.intervals import IntervalStats, interval_stats
from lfscan_cli.errors import AnalysisError, ConfigError
from lfscan_cli.logs.dataflash import BinData, read_bin
from lfscan_cli.logs.formats import log_format, mav_type_name
from lfscan_cli.logs.tlog import TlogData, read_tlog

TLOG_SOURCES = ("gpi", "lpn")
BIN_SOURCES = ("xkf1",)
SOURCES = (*TLOG_SOURCES, *BIN_SOURCES)
_TLOG_MSG = {"gpi": "GLOBAL_POSITION_INT", "lpn": "LOCAL_POSITION_NED"}


@dataclass
class VehicleSeries:
    """One vehicle's velocity samples on a UNIX-seconds clock."""

    path: Path
    sysid: int | None
    source: str
    message: str
    t_s: np.ndarray
    """Sample times, UNIX seconds (boot seconds when `clock == 'boot'`)."""
    vel_ned_m_s: np.ndarray
    """(n, 3) north, east, down velocity in m/s."""
    clock: str
    """'receive' (tlog stamp), 'gps' (DataFlash boot time shifted to UNIX by GPS), 'boot' (no UNIX time)."""
    interval: IntervalStats
    pos_lla: np.ndarray | None = None
    """(n, 3) lat_deg, lon_deg, alt_m (AMSL) when the source carries position (gpi), else None."""
    vehicle: str | None = None
    warnings: list[str] = field(default_factory=list)
    unix_offset_s: float | None = None
    """DataFlash: UNIX - boot seconds the log's own GPS time gave (None for tlogs)."""
    sitl_clock: bool = False
    """DataFlash from ArduPilot SITL: its GPS-derived times are per instance, not a shared clock."""

    def speed_m_s(self, horizontal_only: bool = False) -> np.ndarray:
        """Norm of the velocity vector: 3D by default, north/east only with horizontal_only."""
        v = self.vel_ned_m_s[:, :2] if horizontal_only else self.vel_ned_m_s
        return np.sqrt((v * v).sum(axis=1))

    @property
    def label(self) -> str:
        sid = f"sysid {self.sysid}" if self.sysid is not None else "sysid ?"
        return f"{self.path.name} ({sid}, {self.message})"


def read_any(path: Path, types: set[str] | None) -> TlogData | BinData:
    """Read a log of either format, decoding `types` of that format."""
    if log_format(path) == "bin":
        return read_bin(path, types=types)
    return read_tlog(path, types=types)


def tlog_vehicles(data: TlogData, source: str) -> list[int]:
    """System ids that send the source's message in a tlog."""
    msg = _TLOG_MSG[source]
    return sorted(s for (s, name) in data.counts if name == msg)


def from_tlog(data: TlogData, sysid: int, source: str) -> VehicleSeries:
    """Velocity series of `sysid` from a decoded tlog (source 'gpi' or 'lpn')."""
    msg = _TLOG_MSG[source]
    s = data.get(sysid, msg)
    if s is None:
        raise AnalysisError(f"{data.path.name}: sysid {sysid} sends no {msg} messages")
    comp = s["compid"]
    if comp.size and (comp != comp[0]).any():
        # Several components of one system send it (e.g. a companion computer relaying): keep the
        # most frequent one, the autopilot, rather than interleaving two sources.
        main = int(np.bincount(comp).argmax())
        s = {k: v[comp == main] for k, v in s.items()}
    t = s["time_unix_s"]
    if source == "gpi":
        vel = np.stack([s["vx"], s["vy"], s["vz"]], axis=1).astype(np.float64) * 0.01
        pos = np.stack([s["lat"] * 1e-7, s["lon"] * 1e-7, s["alt"] * 1e-3], axis=1).astype(np.float64)
    else:
        vel = np.stack([s["vx"], s["vy"], s["vz"]], axis=1).astype(np.float64)
        pos = None
    vehicle = None
    hb = data.get(sysid, "HEARTBEAT")
    if hb is not None and hb["type"].size:
        vehicle = mav_type_name(int(np.bincount(hb["type"]).argmax()))
    return VehicleSeries(
        path=data.path,
        sysid=sysid,
        source=source,
        message=msg,
        t_s=t,
        vel_ned_m_s=vel,
        clock="receive",
        interval=interval_stats(t, msg, "receive"),
        pos_lla=pos,
        vehicle=vehicle,
        warnings=list(data.warnings),
    )


def from_bin(data: BinData, source: str = "xkf1") -> VehicleSeries:
    """Velocity series from a decoded DataFlash log: XKF1 (or NKF1) VN/VE/VD of core 0."""
    if source != "xkf1":
        raise ConfigError(f"source {source!r} is for tlogs; a DataFlash log takes 'xkf1'")
    for name in ("XKF1", "NKF1", "EKF1"):  # EKF3, EKF2, and the EKF of ArduPilot 3.2 and older
        s = data.get(name)
        if s is not None and all(c in s for c in ("VN", "VE", "VD")):
            break
    else:
        raise AnalysisError(f"{data.path.name} has no XKF1 (or NKF1, EKF1) velocity records")
    sel = s["C"] == 0 if "C" in s else np.ones(s["VN"].size, dtype=bool)
    if not sel.any():
        raise AnalysisError(f"{data.path.name}: {name} has no records of the primary EKF core (C=0)")
    if "time_unix_s" not in s:
        raise AnalysisError(f"{data.path.name}: its {name} records carry no time stamps")
    t = s["time_unix_s"][sel]
    vel = np.stack([s["VN"][sel], s["VE"][sel], s["VD"][sel]], axis=1).astype(np.float64)
    clock = "gps" if data.time_source == "gps" else "boot"
    return VehicleSeries(
        path=data.path,
        sysid=data.sysid,
        source="xkf1",
        message=name,
        t_s=t,
        vel_ned_m_s=vel,
        clock=clock,
        interval=interval_stats(t, f"{name} (core 0)", clock),
        pos_lla=None,
        vehicle=data.vehicle,
        warnings=list(data.warnings),
        unix_offset_s=data.unix_offset_s,
        sitl_clock=bool(data.sitl),
    )
