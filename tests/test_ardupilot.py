"""The shared ArduPilot facts: mode table, GPS time, names."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli import ardupilot as ap


def test_mode_table_matches_the_dialect_enum() -> None:
    # ardupilotmega.xml's COPTER_MODE enum is generated from ArduCopter's mode.h.
    dialect = {
        v: k.removeprefix("COPTER_MODE_")
        for k, v in vars(mav).items()
        if k.startswith("COPTER_MODE_") and k != "COPTER_MODE_ENUM_END" and isinstance(v, int)
    }
    for number, name in dialect.items():
        assert ap.COPTER_MODE_NAMES[number] == name
    assert (
        ap.COPTER_MODES["POSHOLD"] == 16 and ap.COPTER_MODES["AUTO"] == 3 and ap.COPTER_MODES["BRAKE"] == 17
    )
    assert ap.copter_mode_name(8) == "8"  # POSITION is gone from ArduCopter


def test_mav_result_and_severity_match_mavlink() -> None:
    for number, name in ap.MAV_RESULT_NAMES.items():
        # This pymavlink's dialect lacks CANCELLED (6) and COMMAND_UNSUPPORTED_MAV_FRAME (9) of common.xml.
        assert getattr(mav, f"MAV_RESULT_{name}", number) == number
    assert sum(hasattr(mav, f"MAV_RESULT_{n}") for n in ap.MAV_RESULT_NAMES.values()) >= 8
    for sev in ap.Severity:
        assert getattr(mav, f"MAV_SEVERITY_{sev.name}") == sev
    assert ap.mav_result_name(4) == "FAILED" and ap.mav_result_name(99) == "99"


def test_gps_time_round_trip_and_leap_seconds() -> None:
    t = datetime(2024, 3, 1, 12, 0, 0, tzinfo=UTC).timestamp()
    week, ms = ap.unix_to_gps(t)
    assert ap.gps_to_unix_s(np.array([week]), np.array([ms]))[0] == pytest.approx(t)
    assert ap.gps_leap_s(t) == 18.0
    assert ap.gps_leap_s(datetime(2016, 6, 1, tzinfo=UTC).timestamp()) == 17.0
    assert ap.gps_leap_s(datetime(1980, 6, 1, tzinfo=UTC).timestamp()) == 0.0
    # 2014-10-19 01:04:22 UTC (16 leap seconds then) as ArduCopter 3.1 logged it.
    t14 = datetime(2014, 10, 19, 1, 4, 22, tzinfo=UTC).timestamp()
    w14, ms14 = ap.unix_to_gps(t14)
    assert ap.gps_to_unix_s(np.array([w14]), np.array([ms14]))[0] == pytest.approx(t14)
    assert (w14 * ap.SECONDS_PER_WEEK + ms14 / 1000) - (t14 - ap.GPS_EPOCH_UNIX_S) == pytest.approx(16.0)


def test_firmware_version_packs_like_ardupilot() -> None:
    assert ap.firmware_version(4, 5, 7) == 0x040507FF
