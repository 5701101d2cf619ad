"""Faults on demand: packet loss, latency, outages, battery failure, GPS loss; ports and transports."""

from __future__ import annotations

import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.errors import SimError
from lfscan_cli.sim import FaultConfig, Simulator
from tests.sim.conftest import GCS_SYSID, Client, fast_config, free_tcp_port

pytestmark = pytest.mark.slow


def _collect(c, seconds: float) -> list[tuple[float, int]]:
    """(arrival time, MAVLink seq) of every packet from the vehicle for `seconds`."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = c.conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == c.target:
            out.append((time.monotonic(), m.get_seq()))
    return out


def _loss_from_seq(seqs: list[int]) -> float:
    lost = sum((b - a - 1) % 256 for a, b in zip(seqs, seqs[1:], strict=False))
    return lost / (lost + len(seqs))


def test_packet_loss_measured_by_the_client_matches_the_setting(client_factory) -> None:
    rates = {"GLOBAL_POSITION_INT": 50.0, "ATTITUDE": 50.0, "LOCAL_POSITION_NED": 50.0}
    cfg = fast_config(faults=(FaultConfig(packet_loss_pct=30.0),), rates_hz=rates, seed=11)
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        got = _collect(c, 3.0)
        loss = _loss_from_seq([s for _, s in got])
        assert len(got) > 200, len(got)
        assert loss == pytest.approx(0.30, abs=0.06)
        # Incoming packets are dropped too: the vehicle counts what it kept.
        for _ in range(300):
            c.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        c.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:
            st = sim.link_stats(1)
            if st.received + st.dropped_in >= 301:
                break
            time.sleep(0.05)
        assert st.dropped_in / (st.received + st.dropped_in) == pytest.approx(0.30, abs=0.08)
        # Changed at run time: no loss any more.
        sim.set_fault(1, packet_loss_pct=0.0)
        c.drain()
        assert _loss_from_seq([s for _, s in _collect(c, 1.0)]) == 0.0


def test_outage_stops_traffic_for_its_duration_and_latency_delays_acks(client_factory) -> None:
    cfg = fast_config(faults=(FaultConfig(outage_start_s=1.5, outage_duration_s=1.0),))
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        got = _collect(c, 3.5)
        times = [t for t, _ in got]
        gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
        assert 0.95 < max(gaps) < 1.3  # the outage, plus scheduling slack on a busy machine
        assert sorted(gaps)[-2] < 0.5  # otherwise steady traffic
        # A run-time outage: commands go unanswered while it lasts.
        sim.start_outage(1, 1.2)
        t0 = time.monotonic()
        c.conn.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
        with pytest.raises(AssertionError):
            c.recv("COMMAND_ACK", 0.8)
        first = c.recv(["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE"], 2.0)
        assert first is not None and 1.15 < time.monotonic() - t0 < 1.6
        # One-way latency 0.25 s each way: an ack comes back after about 0.5 s.
        sim.set_fault(1, extra_latency_s=0.25)
        c.drain()
        t0 = time.monotonic()
        assert c.command(31999, timeout_s=2.0) == mav.MAV_RESULT_UNSUPPORTED
        assert 0.48 < time.monotonic() - t0 < 0.8


def _fly_up(sim, c, height_m: float = 6.0) -> None:
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height_m) == mav.MAV_RESULT_ACCEPTED
    sim.wait_vehicle(1, lambda v: v.height_m > height_m - 0.5, 10)


def test_battery_failure_triggers_rtl_and_gps_loss_lands(client_factory) -> None:
    cfg = fast_config(vehicles=2, rtl_alt_m=6.0, faults=(FaultConfig(), FaultConfig(gps_loss_at_s=1.5)))
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        _fly_up(sim, c)
        sim.fail_battery(1, 0.15)
        v = sim.wait_vehicle(1, lambda v: v.mode_name == "RTL", 2)
        assert v.battery_frac <= 0.15
        c.recv("STATUSTEXT", 2, lambda m: "Battery 1 is low" in m.text)
        c.recv("BATTERY_STATUS", 2, lambda m: m.battery_remaining <= 15)
        sim.wait_vehicle(1, lambda v: not v.armed, 20)
        # Too little charge left to arm again.
        c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED

        # Vehicle 2's GPS loss came from its FaultConfig, on the ground: no fix, no arming.
        v2 = sim.vehicle(2)
        assert v2.time_s > 1.5 and not v2.gps_ok
        c2 = Client(cfg.udp_port_base + 1, target=2)
        try:
            c2.wait_link()
            c2.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)
            assert c2.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
            assert any("GPS" in t for t in c2.statustexts)
        finally:
            c2.close()
        sim.lose_gps(1, duration_s=None)
        c.recv("GPS_RAW_INT", 2, lambda m: m.fix_type < 2)
        st = c.recv("SYS_STATUS", 2)
        assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS


def test_gps_loss_in_flight_switches_to_land(client_factory) -> None:
    cfg = fast_config()
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        _fly_up(sim, c)
        sim.lose_gps(1, duration_s=0.5)
        sim.wait_vehicle(1, lambda v: v.mode_name == "LAND" and not v.gps_ok, 2)
        c.recv("STATUSTEXT", 2, lambda m: "EKF Failsafe" in m.text)
        sim.wait_vehicle(1, lambda v: v.gps_ok, 3)  # the fix comes back after its duration
        sim.wait_vehicle(1, lambda v: v.landed and not v.armed, 15)


def test_tcp_server_and_port_in_use_is_a_sim_error() -> None:
    port = free_tcp_port()
    cfg = fast_config(transport="tcp", tcp_port_base=port)
    with Simulator(cfg) as sim:
        assert sim.connection_urls() == [f"tcpout://127.0.0.1:{port}"]
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=GCS_SYSID)
        try:
            hb = conn.wait_heartbeat(timeout=3)
            assert hb is not None and hb.get_srcSystem() == 1
            conn.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            assert ack is not None and ack.result == mav.MAV_RESULT_UNSUPPORTED
        finally:
            conn.close()
        with pytest.raises(SimError, match=f"TCP port {port} .*already in use"):
            Simulator(fast_config(transport="tcp", tcp_port_base=port)).start()
    # Bound by someone else: a clear one-line error, nothing left running.
    blocker = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    blocker.bind(("127.0.0.1", port))
    blocker.listen(1)
    try:
        sim2 = Simulator(fast_config(transport="tcp", tcp_port_base=port))
        with pytest.raises(SimError) as e:
            sim2.start()
        assert "\n" not in str(e.value) and not sim2.running
    finally:
        blocker.close()


def test_bad_fault_settings_are_rejected() -> None:
    with pytest.raises(SimError, match="packet_loss_pct"):
        Simulator(fast_config(faults=(FaultConfig(packet_loss_pct=150.0),)))
    with Simulator(fast_config()) as sim:
        with pytest.raises(SimError, match="unknown fault"):
            sim.set_fault(1, no_such_fault=1.0)
        with pytest.raises(SimError, match="no vehicle"):
            sim.vehicle(7)
        # An outage window set at run time (times from the simulator start) cuts the link.
        sim.set_fault(1, outage_start_s=0.0, outage_duration_s=600.0)
        before = sim.link_stats(1)
        deadline = time.monotonic() + 3.0
        while sim.link_stats(1).dropped_out < before.dropped_out + 5:
            assert time.monotonic() < deadline, "no packets dropped by the outage"
            time.sleep(0.05)
        assert sim.link_stats(1).sent == before.sent


def test_fence_breach_returns_to_launch(client_factory) -> None:
    cfg = fast_config()
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        for name, value in (("FENCE_ALT_MAX", 4.0), ("FENCE_ENABLE", 1.0)):
            c.conn.mav.param_set_send(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
            c.recv("PARAM_VALUE", 3, lambda m, name=name: m.param_id == name)
        _fly_up(sim, c, height_m=3.0)
        assert (
            c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8) == mav.MAV_RESULT_FAILED
        )  # flying already
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000, 0, 0, -8, 0, 0, 0, 0, 0, 0, 0, 0
        )
        v = sim.wait_vehicle(1, lambda v: v.mode_name == "RTL", 5)
        assert 4.0 < v.height_m < 5.0
        assert any("Fence breach" in t for t in c.statustexts) or c.recv(
            "STATUSTEXT", 2, lambda m: "Fence" in m.text
        )
