"""MAVLink protocol details of the simulated ArduCopter, checked with an independent pymavlink client."""

from __future__ import annotations

import os
import random
import socket
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.errors import SimError
from lfscan_cli.sim import FaultConfig, SimConfig, Simulator
from tests.sim.conftest import Client, fast_config


@pytest.fixture(scope="module")
def sim2():
    cfg = fast_config(vehicles=2, gps_warmup_s=0.5)
    with Simulator(cfg) as sim:
        yield sim


@pytest.fixture
def c1(sim2):
    c = Client(sim2.config.udp_port_base, target=1)
    c.wait_link()
    yield c
    c.close()


@pytest.fixture
def c2(sim2):
    c = Client(sim2.config.udp_port_base + 1, target=2)
    c.wait_link()
    yield c
    c.close()


def test_each_vehicle_on_its_own_port_with_its_sysid(c1, c2) -> None:
    assert c1.wait_heartbeat().get_srcSystem() == 1
    assert c2.wait_heartbeat().get_srcSystem() == 2
    m = c2.recv("GLOBAL_POSITION_INT", 3)
    assert m.get_srcSystem() == 2 and m.get_srcComponent() == 1


def test_autopilot_version_and_home_position_on_request(c1) -> None:
    assert (
        c1.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        == mav.MAV_RESULT_ACCEPTED
    )
    av = c1.recv("AUTOPILOT_VERSION", 3)
    for bit in (
        mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
        mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT,
    ):
        assert av.capabilities & bit
    assert av.flight_sw_version >> 24 == 4
    assert c1.command(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mav.MAV_RESULT_ACCEPTED
    c1.recv("AUTOPILOT_VERSION", 3)
    # HOME_POSITION exists once the GPS has a fix (gps_warmup_s = 1 s here; a loaded machine may get
    # here first, and then the request fails as on ArduPilot): ask until the fix, at most 10 s.
    deadline = time.monotonic() + 10.0
    while (r := c1.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)) != 0:
        assert r == mav.MAV_RESULT_FAILED and time.monotonic() < deadline
        time.sleep(0.2)
    hp = c1.recv("HOME_POSITION", 3)
    assert hp.latitude != 0 and hp.altitude > 0
    # A message the vehicle cannot send: a failed request, still acknowledged.
    assert c1.command(mav.MAV_CMD_REQUEST_MESSAGE, 99999) == mav.MAV_RESULT_FAILED


def test_unknown_command_gets_unsupported_ack(c1) -> None:
    assert c1.command(31999) == mav.MAV_RESULT_UNSUPPORTED
    c1.conn.mav.command_int_send(1, 1, 0, 31998, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = c1.recv("COMMAND_ACK", 3, lambda m: m.command == 31998)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED


def test_messages_for_another_system_are_ignored(sim2, c1) -> None:
    # Vehicle 1's link receives commands addressed to system 2: no ack, no effect.
    c1.drain()
    c1.conn.mav.command_long_send(2, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    c1.conn.mav.set_mode_send(2, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
    c1.conn.mav.param_set_send(2, 1, b"RTL_ALT", 999.0, mav.MAV_PARAM_TYPE_INT32)
    with pytest.raises(AssertionError):
        c1.recv(["COMMAND_ACK", "PARAM_VALUE"], 1.0)
    assert sim2.vehicle(1).mode == 0 and sim2.vehicle(2).mode == 0
    # The same command with the right target is answered.
    assert c1.command(mav.MAV_CMD_DO_SET_MODE, 1, 5) == mav.MAV_RESULT_ACCEPTED
    assert sim2.vehicle(1).mode_name == "LOITER"
    assert c1.command(mav.MAV_CMD_DO_SET_MODE, 1, 0) == mav.MAV_RESULT_ACCEPTED


def test_parameters_list_read_set(c1, c2) -> None:
    c1.drain()
    c1.conn.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)
    p = c1.recv("PARAM_VALUE", 3, lambda m: m.param_id == "WPNAV_SPEED")
    assert p.param_value == pytest.approx(1200.0) and p.param_type == mav.MAV_PARAM_TYPE_REAL32
    c1.conn.mav.param_set_send(1, 1, b"WPNAV_SPEED", 800.0, mav.MAV_PARAM_TYPE_REAL32)
    p = c1.recv("PARAM_VALUE", 3, lambda m: m.param_id == "WPNAV_SPEED")
    assert p.param_value == pytest.approx(800.0)
    c1.conn.mav.param_set_send(1, 1, b"WPNAV_SPEED", 1200.0, mav.MAV_PARAM_TYPE_REAL32)
    c1.recv("PARAM_VALUE", 3, lambda m: m.param_id == "WPNAV_SPEED" and m.param_value == 1200.0)
    c2.drain()
    c2.conn.mav.param_request_list_send(2, 1)
    first = c2.recv("PARAM_VALUE", 3)
    seen = {first.param_id: first.param_value}
    while len(seen) < first.param_count:
        m = c2.recv("PARAM_VALUE", 3)
        seen[m.param_id] = m.param_value
    assert seen["SYSID_THISMAV"] == 2.0
    for name in (
        "RTL_ALT",
        "BATT_CAPACITY",
        "FENCE_ENABLE",
        "FENCE_ALT_MAX",
        "WPNAV_SPEED_UP",
        "WPNAV_SPEED_DN",
    ):
        assert name in seen


def test_empty_mission_and_mission_upload_acks(c1) -> None:
    c1.drain()
    c1.conn.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
    assert c1.recv("MISSION_COUNT", 3).count == 0
    c1.conn.mav.mission_count_send(1, 1, 1, mav.MAV_MISSION_TYPE_MISSION)
    req = c1.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST"], 3)
    assert req.seq == 0
    c1.conn.mav.mission_item_int_send(
        1, 1, 0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
        -353632610, 1491652300, 10.0, mav.MAV_MISSION_TYPE_MISSION,
    )  # fmt: skip
    assert c1.recv("MISSION_ACK", 3).type == mav.MAV_MISSION_ACCEPTED
    c1.conn.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
    assert c1.recv("MISSION_COUNT", 3).count == 1
    c1.conn.mav.mission_clear_all_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
    assert c1.recv("MISSION_ACK", 3).type == mav.MAV_MISSION_ACCEPTED
    c1.conn.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_MISSION)
    assert c1.recv("MISSION_COUNT", 3).count == 0


def _rate_hz(c: Client, msg_type: str, seconds: float) -> float:
    c.drain()
    stamps = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = c.conn.recv_match(type=msg_type, blocking=True, timeout=0.2)
        if m is not None:
            stamps.append(time.monotonic())
    if len(stamps) < 2:
        return 0.0
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


@pytest.mark.slow
def test_global_position_int_at_14_hz(c1) -> None:
    assert _rate_hz(c1, "GLOBAL_POSITION_INT", 3.0) == pytest.approx(14.0, abs=1.0)


@pytest.mark.slow
def test_set_message_interval_and_request_data_stream(c2) -> None:
    assert (
        c2.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 40000)
        == mav.MAV_RESULT_ACCEPTED
    )
    assert _rate_hz(c2, "ATTITUDE", 2.0) == pytest.approx(25.0, abs=2.5)
    assert (
        c2.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1)
        == mav.MAV_RESULT_ACCEPTED
    )
    c2.drain()
    with pytest.raises(AssertionError):
        c2.recv("ATTITUDE", 0.6)
    c2.conn.mav.request_data_stream_send(2, 1, mav.MAV_DATA_STREAM_EXTRA1, 5, 1)
    assert _rate_hz(c2, "ATTITUDE", 1.5) == pytest.approx(5.0, abs=1.0)
    assert (
        c2.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 0)
        == mav.MAV_RESULT_ACCEPTED
    )


def test_garbage_and_malformed_packets_do_not_crash(sim2, c1) -> None:
    rng = random.Random(4)
    # The vehicle's own socket: where its packets come from.
    vehicle_addr = next(iter(c1.conn.clients))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mav.MAVLink(None, srcSystem=77, srcComponent=1)
    good = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0).pack(enc)
    try:
        for i in range(400):
            kind = i % 4
            if kind == 0:
                data = os.urandom(rng.randrange(1, 300))
            elif kind == 1:
                data = good[: rng.randrange(1, len(good))]  # truncated frame
            elif kind == 2:
                b = bytearray(good)
                b[rng.randrange(len(b))] ^= 0xFF  # corrupted byte (bad CRC)
                data = bytes(b)
            else:
                data = b"\xfd" + os.urandom(rng.randrange(10, 280))  # a v2 start byte and junk
            s.sendto(data, vehicle_addr)
        # Odd but well-formed values: NaN targets, absurd frames, unknown message ids.
        nan = float("nan")
        for frame in (0, 1, 7, 8, 255):
            s.sendto(
                mav.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, frame, 0, nan, nan, nan, 0, 0, 0, 0, 0, 0, nan, 0
                ).pack(enc),
                vehicle_addr,
            )
        s.sendto(
            mav.MAVLink_command_int_message(
                1, 1, 99, mav.MAV_CMD_DO_REPOSITION, 0, 0, nan, 1, 0, nan, 0, 0, nan
            ).pack(enc),
            vehicle_addr,
        )
        s.sendto(mav.MAVLink_param_set_message(1, 1, b"\xff\xfe", nan, 200).pack(enc), vehicle_addr)
    finally:
        s.close()
    # Answered after the burst: the vehicle handled all of it and is still alive. The burst may
    # overflow a socket buffer on a busy machine, so retry the command like a GCS does.
    for attempt in range(3):
        try:
            assert c1.command(mav.MAV_CMD_DO_SET_MODE, 1, 0, timeout_s=2.0) == mav.MAV_RESULT_ACCEPTED
            break
        except AssertionError:
            if attempt == 2:
                raise
    sim2.check_alive()
    assert sim2.running
    c1.wait_heartbeat()


def test_gps_is_noisy_and_the_ekf_position_is_steady(c2) -> None:
    import statistics

    c2.recv("GPS_RAW_INT", 3, lambda m: m.fix_type >= 3)
    assert (
        c2.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GPS_RAW_INT, 20000)
        == mav.MAV_RESULT_ACCEPTED
    )
    gps, ekf = [], []
    end = time.monotonic() + 1.2
    while time.monotonic() < end:
        m = c2.conn.recv_match(type=["GPS_RAW_INT", "GLOBAL_POSITION_INT"], blocking=True, timeout=0.2)
        if m is None:
            continue
        (gps if m.get_type() == "GPS_RAW_INT" else ekf).append(m.lat * 1e-7 * 111_320.0)  # metres north
    assert (
        c2.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GPS_RAW_INT, 0)
        == mav.MAV_RESULT_ACCEPTED
    )
    assert len(gps) > 30 and len(ekf) > 8
    assert statistics.pstdev(gps) == pytest.approx(0.3, abs=0.12)  # gps_noise_m
    assert statistics.pstdev(ekf) < 0.06


@pytest.mark.parametrize(
    "field_value",
    [
        {"home_lat_deg": 91.0, "home_lon_deg": 0.0},
        {"home_lat_deg": 0.0, "home_lon_deg": 180.5},
        {"home_lat_deg": float("nan"), "home_lon_deg": 0.0},
        {"home_alt_m": float("inf")},
        {"speed_m_s": float("nan")},
        {"speed_up_m_s": -1.0},
        {"physics_rate_hz": 0.0},
        {"rtl_alt_m": -5.0},
        {"wind_tau_s": 0.0},
        {"battery_low_frac": 1.5},
        {"rates_hz": {"GLOBAL_POSITION_INT": float("nan")}},
        {"udp_host": "999.1.1.1"},
        {"tcp_host": "bad host"},
        {"faults": (FaultConfig(outage_start_s=-1.0),)},
        {"faults": (FaultConfig(jitter_s=float("inf")),)},
    ],
)
def test_simconfig_rejects_invalid_values(field_value) -> None:
    with pytest.raises(SimError):
        SimConfig(**field_value).validate()


def test_simconfig_accepts_valid_hosts() -> None:
    for host in ("127.0.0.1", "::1", "localhost", "gcs-1.example.org"):
        SimConfig(udp_host=host, tcp_host=host).validate()
