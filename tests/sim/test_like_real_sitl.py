"""The simulator next to the real ArduCopter SITL (../shared/ardupilot): where they differ, the real one is
right. Same questions to both over MAVLink, same answers expected (what streams unasked, the 4.7
parameter names, the geofence bits of SYS_STATUS, signing). Skipped where the binary is absent.

Start it under the machine's SITL lock: `flock /tmp/lfscan-sitl.lock .venv/bin/pytest -m slow ...`.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.mavlink_signing import key_from_passphrase, signing_timestamp
from lfscan_cli.sim import Simulator
from tests.conftest import NO_ARDUCOPTER, arducopter_binary
from tests.sim.conftest import fast_config

BINARY = arducopter_binary()
KEY = key_from_passphrase("lfscan sitl comparison")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(BINARY is None, reason=NO_ARDUCOPTER),
]


def _connect(url: str):
    end = time.monotonic() + 20
    while True:
        try:
            c = mavutil.mavlink_connection(url, source_system=255, source_component=190)
            if c.wait_heartbeat(timeout=10) is not None:
                return c
        except OSError:
            pass
        if time.monotonic() > end:
            raise AssertionError(f"no heartbeat on {url}")
        time.sleep(0.5)


def _types_for(c, seconds: float) -> set[str]:
    seen: set[str] = set()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = c.recv_match(blocking=True, timeout=0.3)
        if m is not None and m.get_srcSystem() == 1:
            seen.add(m.get_type())
        c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    return seen


def _param(c, name: str) -> float | None:
    c.mav.param_request_read_send(1, 1, name.encode(), -1)
    m = c.recv_match(
        type="PARAM_VALUE", blocking=True, timeout=3, condition=f"PARAM_VALUE.param_id=='{name}'"
    )
    return None if m is None else float(m.param_value)


def _fence_bits(c) -> tuple[bool, bool, bool]:
    c.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1)
    m = c.recv_match(type="SYS_STATUS", blocking=True, timeout=5)
    assert m is not None
    bit = mav.MAV_SYS_STATUS_GEOFENCE
    return (
        bool(m.onboard_control_sensors_present & bit),
        bool(m.onboard_control_sensors_enabled & bit),
        bool(m.onboard_control_sensors_health & bit),
    )


def _ack(c, seconds: float = 2.0):
    c.mav.command_long_send(
        1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0
    )
    return c.recv_match(type="COMMAND_ACK", blocking=True, timeout=seconds)


def _answers(c, signed_c) -> dict:
    """The same questions to one autopilot: `c` unsigned, `signed_c` a second link that will sign."""
    out: dict = {"unasked": _types_for(c, 5.0)}
    out["names"] = {
        n: _param(c, n) is not None for n in ("MAV_SYSID", "MAV_GCS_SYSID", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT")
    }
    out["fence_bits"] = _fence_bits(c)
    c.mav.setup_signing_send(1, 1, list(KEY), signing_timestamp(time.time()))
    time.sleep(0.5)
    out["unsigned_ack"] = _ack(signed_c) is not None
    signed_c.setup_signing(KEY, sign_outgoing=True, link_id=7)
    a = _ack(signed_c, 3.0)
    out["signed_ack"] = None if a is None else int(a.result)
    c.mav.setup_signing_send(1, 1, [0] * 32, 0)  # (SERIAL0 of the real one takes it unsigned)
    return out


def test_simulator_answers_like_the_real_sitl(tmp_path: Path) -> None:
    from lfscan_cli.flight.sitl import SitlProcess, free_instances, instance_ports

    inst = free_instances(1, start=40)[0]
    real = SitlProcess(
        str(BINARY), tmp_path / "sitl", instance=inst, sysid=1, home="47.397742,8.545594,488,0"
    )
    real.start()
    try:
        real.check_started()
        ports = instance_ports(inst)
        c0 = _connect(f"tcp:127.0.0.1:{ports['tcp0']}")
        c1 = _connect(f"tcp:127.0.0.1:{ports['tcp1']}")  # SERIAL1: ArduPilot signs and checks here
        got_real = _answers(c0, c1)
        c0.close()
        c1.close()
    finally:
        real.stop()
    with Simulator(fast_config(stream_unasked=False)) as sim:
        url = f"udpin:127.0.0.1:{sim.config.udp_port_base}"
        s0 = _connect(url)
        got_sim = _answers(s0, s0)
        s0.close()
    # Nothing but heartbeats (and the odd TIMESYNC, STATUSTEXT, a PARAM_VALUE the firmware changed at
    # boot) until asked, in both.
    chatter = {"HEARTBEAT", "TIMESYNC", "STATUSTEXT"}
    assert "HEARTBEAT" in got_real["unasked"] and got_real["unasked"] <= chatter | {"BAD_DATA", "PARAM_VALUE"}
    assert "HEARTBEAT" in got_sim["unasked"] and got_sim["unasked"] <= chatter
    assert got_sim["names"] == got_real["names"] == dict.fromkeys(got_real["names"], True)
    assert got_sim["fence_bits"] == got_real["fence_bits"] == (True, False, True)
    assert got_real["unsigned_ack"] is False and got_sim["unsigned_ack"] is False
    assert got_real["signed_ack"] == got_sim["signed_ack"] == mav.MAV_RESULT_ACCEPTED
