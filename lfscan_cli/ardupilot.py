"""ArduPilot facts shared by the simulator, flight and logs: one table each, checked against ArduPilot.

Sources (ArduPilot master unless a version is named): ArduCopter `mode.h` (custom modes), MAVLink
`common.xml` (MAV_RESULT, MAV_SEVERITY), `AP_Vehicle/ModeReason.h` (the Rsn column of DataFlash MODE
records), `AP_Logger/AP_Logger.h` (EV ids, ERR subsystems and codes), `AP_Arming` (the force magic),
`AP_GPS` (GPS epoch) and IERS Bulletin C (leap seconds). pymavlink's `mavutil.mode_mapping_acm` also
lists two numbers ArduCopter no longer has (8 POSITION, 10 OF_LOITER) and is not used here.

Everything here is plain data and pure functions: no I/O, no pymavlink, so every layer may import it.
"""

from __future__ import annotations

import bisect
from datetime import UTC, datetime
from enum import IntEnum

import numpy as np


class CopterMode(IntEnum):
    """ArduCopter flight modes: HEARTBEAT.custom_mode, MAV_CMD_DO_SET_MODE param2, DataFlash MODE.Mode."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


COPTER_MODES: dict[str, int] = {m.name: int(m) for m in CopterMode}
"""Mode name -> number, every ArduCopter mode."""
COPTER_MODE_NAMES: dict[int, str] = {int(m): m.name for m in CopterMode}
"""Mode number -> name."""


def copter_mode_name(number: int) -> str:
    """The mode's name, or its number as text when ArduCopter has no such mode."""
    return COPTER_MODE_NAMES.get(int(number), str(int(number)))


MAV_RESULT_NAMES: dict[int, str] = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "COMMAND_UNSUPPORTED_MAV_FRAME",
}
"""COMMAND_ACK.result -> name (MAVLink MAV_RESULT without its prefix)."""


def mav_result_name(result: int) -> str:
    """MAV_RESULT name, or the number as text for a value MAVLink does not define."""
    return MAV_RESULT_NAMES.get(int(result), str(int(result)))


class Severity(IntEnum):
    """STATUSTEXT.severity (MAV_SEVERITY): lower is more severe."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


STATUSTEXT_MAX_CHARS = 50
"""STATUSTEXT.text length; ArduPilot cuts longer texts (it has no chunking for them)."""

ARM_DISARM_FORCE_MAGIC = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that skips the pre-arm checks (arm) or the landed check (disarm)."""


class ModeReason(IntEnum):
    """Why the mode changed: DataFlash MODE.Rsn (AP_Vehicle/ModeReason.h, first entries)."""

    UNKNOWN = 0
    RC_COMMAND = 1
    GCS_COMMAND = 2
    RADIO_FAILSAFE = 3
    BATTERY_FAILSAFE = 4
    GCS_FAILSAFE = 5
    EKF_FAILSAFE = 6
    GPS_GLITCH = 7
    MISSION_END = 8
    THROTTLE_LAND_ESCAPE = 9
    FENCE_BREACHED = 10
    TERRAIN_FAILSAFE = 11
    BRAKE_TIMEOUT = 12
    FLIP_COMPLETE = 13
    AVOIDANCE = 14
    AVOIDANCE_RECOVERY = 15
    THROW_COMPLETE = 16
    TERMINATE = 17
    TOY_MODE = 18
    CRASH_FAILSAFE = 19


class LogEvent(IntEnum):
    """DataFlash EV.Id values that the simulator writes (AP_Logger LogEvent)."""

    ARMED = 10
    DISARMED = 11
    LAND_COMPLETE = 18


class LogErrorSubsystem(IntEnum):
    """DataFlash ERR.Subsys values (AP_Logger LogErrorSubsystem)."""

    FAILSAFE_RADIO = 5
    FAILSAFE_BATT = 6
    FAILSAFE_GPS = 7
    FAILSAFE_GCS = 8
    FAILSAFE_FENCE = 9
    FLIGHT_MODE = 10
    GPS = 11
    CRASH_CHECK = 12
    EKFCHECK = 16


class LogErrorCode(IntEnum):
    """DataFlash ERR.ECode values used with the subsystems above (one name per value)."""

    RESOLVED = 0
    """FAILSAFE_RESOLVED / ERROR_RESOLVED."""
    OCCURRED = 1
    """FAILSAFE_OCCURRED; with CRASH_CHECK: CRASH_CHECK_CRASH."""
    BAD_VARIANCE = 2
    """With EKFCHECK: EKFCHECK_BAD_VARIANCE."""


class GcsFailsafe(IntEnum):
    """FS_GCS_ENABLE: what ArduCopter does after FS_GCS_TIMEOUT without a GCS heartbeat while armed."""

    DISABLED = 0
    RTL = 1
    CONTINUE_MISSION = 2  # deprecated since 4.0: treated as RTL outside AUTO
    SMART_RTL_OR_RTL = 3
    SMART_RTL_OR_LAND = 4
    LAND = 5
    AUTO_DO_LAND_START_OR_RTL = 6
    BRAKE_OR_LAND = 7


FS_GCS_TIMEOUT_DEFAULT_S = 5.0
"""ArduCopter's default FS_GCS_TIMEOUT (seconds; the parameter exists since 4.1)."""

SYSID_PARAM_NAMES = ("SYSID_THISMAV", "MAV_SYSID")
"""The vehicle's own system id parameter: SYSID_THISMAV up to 4.6, MAV_SYSID from 4.7."""


def firmware_version(major: int, minor: int, patch: int, release_type: int = 255) -> int:
    """AUTOPILOT_VERSION.flight_sw_version: major, minor, patch, FIRMWARE_VERSION_TYPE (255 official)."""
    return (major << 24) | (minor << 16) | (patch << 8) | release_type


# == GPS time ========================================================================================
GPS_EPOCH_UNIX_S = 315_964_800
"""1980-01-06T00:00:00Z, the start of GPS week 0, in UNIX seconds."""
SECONDS_PER_WEEK = 604_800

# (UTC date from which it holds, GPS - UTC seconds). GPS time runs ahead of UTC by the leap seconds
# inserted since 1980; IERS announced none after 2017-01-01 (checked: Bulletin C 70, 2025).
_LEAP_TABLE = (
    ((1981, 7, 1), 1),
    ((1982, 7, 1), 2),
    ((1983, 7, 1), 3),
    ((1985, 7, 1), 4),
    ((1988, 1, 1), 5),
    ((1990, 1, 1), 6),
    ((1991, 1, 1), 7),
    ((1992, 7, 1), 8),
    ((1993, 7, 1), 9),
    ((1994, 7, 1), 10),
    ((1996, 1, 1), 11),
    ((1997, 7, 1), 12),
    ((1999, 1, 1), 13),
    ((2006, 1, 1), 14),
    ((2009, 1, 1), 15),
    ((2012, 7, 1), 16),
    ((2015, 7, 1), 17),
    ((2017, 1, 1), 18),
)
_LEAP_UNIX = tuple(datetime(*d, tzinfo=UTC).timestamp() for d, _ in _LEAP_TABLE)
_LEAP_S = tuple(float(s) for _, s in _LEAP_TABLE)
GPS_LEAP_S = _LEAP_S[-1]
"""GPS - UTC seconds in force now (18 since 2017-01-01)."""


def gps_leap_s(unix_s: float) -> float:
    """GPS - UTC seconds in force at a UNIX time (0 before the first leap second)."""
    i = bisect.bisect_right(_LEAP_UNIX, unix_s) - 1
    return _LEAP_S[i] if i >= 0 else 0.0


def gps_to_unix_s(week: np.ndarray, ms_of_week: np.ndarray) -> np.ndarray:
    """UNIX seconds from GPS week and milliseconds of week, minus the GPS-UTC leap seconds then in force."""
    gps_as_unix = (
        GPS_EPOCH_UNIX_S
        + np.asarray(week, np.float64) * float(SECONDS_PER_WEEK)
        + np.asarray(ms_of_week, np.float64) * 1e-3
    )
    leap_unix = np.asarray(_LEAP_UNIX)
    # Look up with the newest offset first: only within 18 s after a leap can that pick the wrong row.
    idx = np.searchsorted(leap_unix, gps_as_unix - GPS_LEAP_S, side="right") - 1
    leap = np.where(idx >= 0, np.asarray(_LEAP_S)[np.maximum(idx, 0)], 0.0)
    return gps_as_unix - leap


def unix_to_gps(unix_s: float) -> tuple[int, int]:
    """GPS week and milliseconds of week for a UNIX time (the leap seconds then in force added)."""
    gps_s = unix_s - GPS_EPOCH_UNIX_S + gps_leap_s(unix_s)
    week = int(gps_s // SECONDS_PER_WEEK)
    return week, int(round((gps_s - week * SECONDS_PER_WEEK) * 1000.0))
