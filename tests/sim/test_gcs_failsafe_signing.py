"""The simulator's GCS failsafe and MAVLink 2 signing, as ArduCopter has them, seen by a pymavlink GCS."""

from __future__ import annotations

import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.config import unranged_numbers
from lfscan_cli.errors import ConfigError, SimError
from lfscan_cli.mavlink_signing import key_from_passphrase, signing_timestamp
from lfscan_cli.sim import FaultConfig, SimConfig, Simulator
from lfscan_cli.sim.simulator import ClockMonitor
from tests.sim.conftest import Client, fast_config

KEY = key_from_passphrase("lfscan test")
GCS = 255  # SYSID_MYGCS: only its heartbeats count for the GCS failsafe


class Heartbeats:
    """A GCS heartbeat at 2 Hz on a client's link until stopped (as MAVSDK and MAVProxy send them)."""

    def __init__(self, c: Client) -> None:
        self.c = c
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            self.c.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def _gcs(sim: Simulator, sysid: int = GCS) -> Client:
    c = Client(sim.config.udp_port_base)
    c.conn.source_system = c.conn.mav.srcSystem = sysid  # mavutil remakes .mav on the first MAVLink 2 frame
    c.wait_link()
    return c


def _fly_up(c: Client, sim: Simulator) -> None:
    sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 6) == mav.MAV_RESULT_ACCEPTED
    sim.wait_vehicle(1, lambda v: v.height_m > 5.5, 8)


@pytest.mark.slow
def test_silent_gcs_in_flight_returns_and_lands_at_launch() -> None:
    # ~12 s: what a SIGKILLed lfscan leaves behind (its heartbeats stop) must come home on its own.
    with Simulator(fast_config(fs_gcs_enable=1, fs_gcs_timeout_s=2.0)) as sim:
        c = _gcs(sim)
        beats = Heartbeats(c)
        _fly_up(c, sim)
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000, 15, 10, -6, 0, 0, 0, 0, 0, 0, 0, 0
        )
        sim.wait_vehicle(1, lambda v: abs(v.north_m - v.home_north_m - 15) < 1, 8)
        _texts(c)  # read the backlog, so the socket has room for what comes next
        beats.stop()
        t_silent = time.monotonic()
        v = sim.wait_vehicle(1, lambda v: v.mode_name == "RTL", 4)
        assert 1.4 <= time.monotonic() - t_silent < 3.5  # the last beat came up to 0.5 s before
        assert "GCS Failsafe" in _texts(c)
        v = sim.wait_vehicle(1, lambda v: v.landed and not v.armed, 20)
        assert abs(v.north_m - v.home_north_m) < 0.5 and abs(v.east_m - v.home_east_m) < 0.5


def _texts(c: Client) -> list[str]:
    """Every STATUSTEXT received so far, the unread backlog included (read it within a few seconds:
    the kernel drops datagrams once a socket's buffer is full)."""
    time.sleep(0.3)
    while (m := c.conn.recv_match(blocking=False)) is not None:
        if m.get_type() == "STATUSTEXT":
            c.statustexts.append(m.text)
    return c.statustexts


@pytest.mark.slow
def test_gcs_failsafe_as_arducopter_on_the_ground_and_when_off() -> None:
    # ~6 s.
    with Simulator(fast_config(vehicles=1, fs_gcs_enable=1, fs_gcs_timeout_s=2.0)) as sim:
        other = _gcs(sim, sysid=250)  # not SYSID_MYGCS: its heartbeats do not keep the failsafe away
        c = _gcs(sim)
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        beats = Heartbeats(other)
        # Armed on the ground and the GCS falls silent: ArduCopter disarms.
        sim.wait_vehicle(1, lambda v: not v.armed, 4)
        beats.stop()
        assert "GCS Failsafe - Disarming" in _texts(c)
        # While the GCS stays silent, arming is refused (the real 4.7 SITL: "PreArm: GCS failsafe on").
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
        assert "PreArm: GCS failsafe on" in _texts(c)
    # Off (FS_GCS_ENABLE 0, ArduCopter's default), or a GCS never heard: nothing happens.
    with Simulator(fast_config(vehicles=1, fs_gcs_enable=0, fs_gcs_timeout_s=2.0)) as sim:
        c = _gcs(sim)
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        time.sleep(2.5)
        assert sim.vehicle(1).armed


def _signed_client(sim: Simulator, key: bytes, link_id: int = 1) -> Client:
    c = _gcs(sim)  # (its first, unsigned heartbeat is refused and counted)
    c.conn.setup_signing(key, sign_outgoing=True, link_id=link_id)
    return c


def test_signing_unsigned_and_forged_commands_have_no_effect_signed_ones_do() -> None:
    with Simulator(fast_config(signing_key=KEY)) as sim:
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        plain = Client(sim.config.udp_port_base)
        plain.wait_link()
        hb = plain.wait_heartbeat()
        assert hb.get_header().incompat_flags & mav.MAVLINK_IFLAG_SIGNED  # the vehicle signs its frames
        plain.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        with pytest.raises(AssertionError):
            plain.recv("COMMAND_ACK", 1.0)  # ignored: no effect, no answer (as ArduPilot)
        assert sim.vehicle(1).mode_name == "STABILIZE" and sim.link_stats(1).rejected_unsigned >= 1
        forged = _signed_client(sim, key_from_passphrase("guess"))
        forged.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        with pytest.raises(AssertionError):
            forged.recv("COMMAND_ACK", 1.0)
        assert sim.link_stats(1).rejected_signature >= 1 and sim.vehicle(1).mode_name == "STABILIZE"
        good = _signed_client(sim, KEY)
        assert good.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        ack_sig = good.last["COMMAND_ACK"]._signed
        assert ack_sig and sim.vehicle(1).mode_name == "GUIDED"
        # A replayed signed frame (captured off the air) is refused.
        before = sim.link_stats(1).rejected_signature
        frame = good.conn.mav.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0).pack(
            good.conn.mav
        )
        good.conn.write(frame)
        good.recv("COMMAND_ACK", 2)
        good.conn.write(frame)
        time.sleep(0.5)
        assert sim.link_stats(1).rejected_signature == before + 1
        for c in (plain, forged, good):
            c.close()


def test_setup_signing_as_ardupilot() -> None:
    with Simulator(fast_config()) as sim:
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        c = _gcs(sim)
        c.conn.mav.setup_signing_send(1, 1, list(KEY), signing_timestamp(time.time()))
        time.sleep(0.3)
        c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
        with pytest.raises(AssertionError):
            c.recv("COMMAND_ACK", 1.0)  # signing is on now: the unsigned command is ignored
        c.conn.setup_signing(KEY, sign_outgoing=True, link_id=2)
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        # Not while armed (ArduPilot refuses to change keys in flight).
        c.conn.mav.setup_signing_send(1, 1, [0] * 32, 0)
        time.sleep(0.3)
        c.conn.disable_signing()
        c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0)
        with pytest.raises(AssertionError):
            c.recv("COMMAND_ACK", 1.0)
        # Disarmed, an all-zero key with timestamp 0 (signed with the current key) turns signing off.
        c.conn.setup_signing(KEY, sign_outgoing=True, link_id=3)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
        c.conn.mav.setup_signing_send(1, 1, [0] * 32, 0)
        time.sleep(0.3)
        c.conn.disable_signing()
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 5) == mav.MAV_RESULT_ACCEPTED
        c.close()


def test_geofence_health_bit_4_7_names_and_quiet_streams() -> None:
    with Simulator(fast_config(stream_unasked=False)) as sim:
        c = Client(sim.config.udp_port_base)
        c.wait_link()
        time.sleep(1.0)
        c.drain()
        t_end = time.monotonic() + 1.0
        seen = set()
        while time.monotonic() < t_end:
            m = c.conn.recv_match(blocking=True, timeout=0.3)
            if m is not None:
                seen.add(m.get_type())
        assert seen <= {"HEARTBEAT", "STATUSTEXT"}  # as ArduPilot: nothing else until asked
        c.conn.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_ALL, 4, 1)
        st = c.recv("SYS_STATUS", 2)
        # A missing GEOFENCE health bit makes MAVProxy announce "fence breach" at connect.
        assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_GEOFENCE
        assert st.onboard_control_sensors_present & mav.MAV_SYS_STATUS_GEOFENCE
        assert not st.onboard_control_sensors_enabled & mav.MAV_SYS_STATUS_GEOFENCE  # FENCE_ENABLE 0
        for new, old in (("MAV_SYSID", 1.0), ("MAV_GCS_SYSID", 255.0)):
            c.conn.mav.param_request_read_send(1, 1, new.encode(), -1)
            p = c.recv("PARAM_VALUE", 2, lambda m, n=new: m.param_id == n)
            assert p.param_value == old
        c.close()


def test_every_sim_setting_has_a_range_and_bad_ones_are_one_line_errors() -> None:
    assert unranged_numbers(SimConfig) == [] and unranged_numbers(FaultConfig) == []
    for kw, key in (
        ({"rates_hz": {"GLOBAL_POSITION_INT": 1e9}}, "sim.rates_hz.GLOBAL_POSITION_INT"),
        ({"physics_rate_hz": 1e7}, "sim.physics_rate_hz"),
        ({"fs_gcs_timeout_s": float("inf")}, "sim.fs_gcs_timeout_s"),
        ({"battery_cells": 12}, "sim.battery_cells"),
        ({"signing_key": b"short"}, "sim.signing_key"),
    ):
        with pytest.raises(SimError) as e:
            SimConfig(**kw)
        assert isinstance(e.value, ConfigError) and str(e.value).startswith(key) and "\n" not in str(e.value)


def test_clock_monitor_warns_when_the_simulator_falls_behind() -> None:
    m = ClockMonitor(0.0, 250)
    for _ in range(250):  # 5 s of wall clock, 5 s simulated, but 3 of 4 telemetry messages skipped
        m.stepped(0.02)
    ev = m.observe(5.0, sent=1000, missed=3000)
    assert ev is not None and ev["event"] == "sim_clock_slow" and "250 vehicles" in ev["message"]
    assert m.observe(6.0, 1000, 3000) is None  # within the window
    for _ in range(250):
        m.stepped(0.02)
    ev = m.observe(10.0, sent=2000, missed=3000)
    assert ev is not None and ev["event"] == "sim_clock_ok"
    # Physics that lags (time dropped) counts as well.
    m2 = ClockMonitor(0.0, 8)
    m2.stepped(2.0)
    assert m2.observe(5.0, 10, 0)["event"] == "sim_clock_slow"


def test_signed_frames_carry_the_clock_so_late_joiners_accept_them() -> None:
    from lfscan_cli.mavlink_signing import SignedLink, Verdict

    with Simulator(fast_config(signing_key=KEY)) as sim:
        v = sim.vehicles[1]
        # As if the vehicle had sent frames for hours without its clock moving: pymavlink's count only.
        v.mav.signing.timestamp = signing_timestamp(time.time() - 3600)
        c = Client(sim.config.udp_port_base)
        c.wait_link()
        hb = c.wait_heartbeat()
        assert SignedLink(KEY).verify(bytes(hb.get_msgbuf())) is Verdict.OK
        c.close()


def test_lfscan_signing_module_and_the_simulator_understand_each_other() -> None:
    # What the flight relay does on MAVSDK's behalf: sign raw frames going out, verify raw frames coming in.
    from lfscan_cli.mavlink_signing import SignedLink, Verdict

    with Simulator(fast_config(signing_key=KEY)) as sim:
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        c = _gcs(sim)
        link = SignedLink(KEY, link_id=4)
        enc = mav.MAVLink(None, GCS, 190)
        cmd = enc.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0).pack(enc)
        c.conn.write(link.sign(cmd))
        ack = c.recv("COMMAND_ACK", 3, lambda m: m.command == mav.MAV_CMD_DO_SET_MODE)
        assert ack.result == mav.MAV_RESULT_ACCEPTED and sim.vehicle(1).mode_name == "GUIDED"
        assert link.verify(bytes(ack.get_msgbuf())) is Verdict.OK
        c.close()


def test_a_slow_loop_warns_and_then_recovers() -> None:
    """The real loop, slowed: each vehicle's telemetry turn takes 150 ms (as with hundreds of vehicles on
    one core), so the streams fall below their rates; the simulator says so, and says when it is back."""
    events: list[dict] = []
    slow = {"on": True}
    with Simulator(fast_config(vehicles=2, logs_dir=None), on_event=events.append) as sim:
        for v in sim.vehicles.values():

            def send_due(now: float, orig=v.send_due) -> None:
                if slow["on"]:
                    time.sleep(0.15)
                orig(now)

            v.send_due = send_due  # type: ignore[method-assign]
        t_end = time.monotonic() + 15.0
        while not events and time.monotonic() < t_end:
            time.sleep(0.05)
        assert [e["event"] for e in events] == ["sim_clock_slow"], events
        assert events[0]["telemetry_factor"] < 0.9 and "2 vehicles" in events[0]["message"]
        slow["on"] = False
        t_end = time.monotonic() + 15.0
        while len(events) < 2 and time.monotonic() < t_end:
            time.sleep(0.05)
        assert events[-1]["event"] == "sim_clock_ok", events
