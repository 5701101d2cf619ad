"""What kind of log a file is, and the readable names of the values a log carries.

Format detection and vehicle vocabulary (MAV_TYPE, MAV_AUTOPILOT, firmware banners) live beside the
readers, so that `logs/summary.py` and the analysis layer share them without the logs layer importing
analysis.
"""

from __future__ import annotations

from pathlib import Path

from lfscan_cli.errors import LogFormatError
from lfscan_cli.logs.dataflash import is_dataflash
from lfscan_cli.logs.tlog import is_tlog


def log_format(path: str | Path) -> str:
    """'tlog' or 'bin' by content (extension as tie-breaker); raises LogFormatError otherwise."""
    path = Path(path)
    if not path.exists():
        raise LogFormatError(f"no such log: {path}")
    if path.is_dir():
        raise LogFormatError(f"{path} is a folder, not a log file")
    if path.stat().st_size == 0:
        raise LogFormatError(f"{path} is empty")
    if is_dataflash(path):
        return "bin"
    if is_tlog(path):
        return "tlog"
    ext = path.suffix.lower()
    if ext in (".bin", ".log"):
        return "bin"
    if ext in (".tlog", ".mavlink"):
        return "tlog"
    raise LogFormatError(f"{path} is neither a MAVLink tlog nor a DataFlash .bin log")


_MAV_TYPES = {
    0: "generic",
    1: "fixed wing",
    2: "quadrotor",
    3: "coaxial",
    4: "helicopter",
    6: "GCS",
    10: "ground rover",
    12: "submarine",
    13: "hexarotor",
    14: "octorotor",
    15: "tricopter",
    19: "VTOL tailsitter duo",
    20: "VTOL tailsitter quad",
    21: "VTOL tiltrotor",
    22: "VTOL fixed rotor",
    26: "gimbal",
    27: "ADSB",
}


def mav_type_name(t: int) -> str:
    """Readable MAV_TYPE (HEARTBEAT.type)."""
    if t in _MAV_TYPES:
        return _MAV_TYPES[t]
    try:
        from pymavlink.dialects.v20 import ardupilotmega as d

        e = d.enums["MAV_TYPE"][t]
        return e.name.removeprefix("MAV_TYPE_").lower().replace("_", " ")
    except (KeyError, ImportError):
        return f"type {t}"


_AUTOPILOTS = {0: "generic", 3: "ArduPilot", 8: "no autopilot", 12: "PX4", 18: "Paparazzi"}


def autopilot_name(a: int) -> str:
    """Readable MAV_AUTOPILOT (HEARTBEAT.autopilot)."""
    return _AUTOPILOTS.get(a, f"autopilot {a}")


_BANNER_PREFIXES = ("ArduCopter", "ArduPlane", "ArduRover", "ArduSub", "APM:", "PX4", "Blimp")
_VEHICLE_KINDS = (
    ("ArduCopter", "copter"),
    ("ArduPlane", "plane"),
    ("ArduRover", "rover"),
    ("ArduSub", "sub"),
)


def firmware_banner(texts: list[str]) -> str | None:
    """The first firmware banner (e.g. 'ArduCopter V4.5.7 (2a3dc4b7)') among status texts."""
    for s in texts:
        if s.startswith(_BANNER_PREFIXES):
            return s
    return None


def vehicle_kind(banner: str | None) -> str | None:
    """'copter', 'plane', 'rover' or 'sub' from an ArduPilot banner; None when it names none."""
    if banner:
        for prefix, kind in _VEHICLE_KINDS:
            if banner.startswith(prefix):
                return kind
    return None
