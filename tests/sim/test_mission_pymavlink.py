"""An independent pymavlink ground station flies a full mission: GUIDED, arm, takeoff, goto, RTL, land."""

from __future__ import annotations

import math

import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.sim import Simulator
from tests.sim.conftest import fast_config

pytestmark = pytest.mark.slow


def test_guided_takeoff_goto_rtl_lands_disarmed_at_home(client_factory) -> None:
    cfg = fast_config(vehicles=1, home_lat_deg=47.0, home_lon_deg=8.0, home_alt_m=400.0)
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        hb = c.recv("HEARTBEAT", 3, latest=True)
        assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == 0

        # Takeoff outside GUIDED is refused, as in ArduCopter.
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == mav.MAV_RESULT_FAILED

        c.conn.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        ack = c.recv("COMMAND_ACK", 3, lambda m: m.command == mav.MAVLINK_MSG_ID_SET_MODE)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        c.recv("HEARTBEAT", 3, lambda m: m.custom_mode == 4, latest=True)

        c.recv("GPS_RAW_INT", 5, lambda m: m.fix_type >= 3)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        c.recv("HEARTBEAT", 3, lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, latest=True)

        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == mav.MAV_RESULT_ACCEPTED
        c.recv(
            "EXTENDED_SYS_STATE",
            5,
            lambda m: m.landed_state in (mav.MAV_LANDED_STATE_TAKEOFF, mav.MAV_LANDED_STATE_IN_AIR),
        )
        c.recv("GLOBAL_POSITION_INT", 15, lambda m: m.relative_alt > 9500)

        # Go 25 m north, 15 m east of home at 12 m above home (relative-altitude frame).
        home = sim.home_lla(1)
        lat, lon, _ = pymap3d.ned2geodetic(25.0, 15.0, 0.0, *home)
        c.conn.mav.set_position_target_global_int_send(
            0, 1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, int(lat * 1e7), int(lon * 1e7), 12.0,
            0, 0, 0, 0, 0, 0, 0, 0,
        )  # fmt: skip
        tgt = c.recv("POSITION_TARGET_GLOBAL_INT", 5, lambda m: abs(m.lat_int - int(lat * 1e7)) <= 2)
        assert abs(tgt.lon_int - int(lon * 1e7)) <= 2 and abs(tgt.alt - (home[2] + 12.0)) < 0.05

        def near_target(m) -> bool:
            n, e, d = pymap3d.geodetic2ned(m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, *home)
            return math.hypot(n - 25.0, e - 15.0) < 0.5 and abs(-d - 12.0) < 0.5

        c.recv("GLOBAL_POSITION_INT", 20, near_target)
        truth = sim.vehicle(1)
        assert math.hypot(truth.north_m - 25.0, truth.east_m - 15.0) < 0.6

        # Other GUIDED target forms: an offset from where it is, body frame after a yaw, a velocity,
        # and DO_REPOSITION as COMMAND_LONG (relative altitude).
        ignore_all_but_pos = 0b110111111000
        here = sim.vehicle(1)
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_OFFSET_NED, ignore_all_but_pos, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
        v = sim.wait_vehicle(
            1, lambda v: v.target_ned_m is not None and abs(v.target_ned_m[1] - (here.east_m - 5)) < 0.5, 3
        )
        assert v.target_ned_m[0] == pytest.approx(here.north_m, abs=0.5)
        sim.wait_vehicle(
            1, lambda v: math.hypot(v.north_m - v.target_ned_m[0], v.east_m - v.target_ned_m[1]) < 0.3, 10
        )
        yaw_only = 0b100111111111
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, yaw_only, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.pi / 2, 0
        )
        sim.wait_vehicle(1, lambda v: abs(v.yaw_deg - 90.0) < 1.0, 5)
        here = sim.vehicle(1)
        c.conn.mav.set_position_target_local_ned_send(
            0,
            1,
            1,
            mav.MAV_FRAME_BODY_OFFSET_NED,
            ignore_all_but_pos | (1 << 10),
            4,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )
        # 4 m forward while facing east is 4 m east.
        sim.wait_vehicle(
            1, lambda v: math.hypot(v.north_m - here.north_m, v.east_m - here.east_m - 4.0) < 0.3, 10
        )
        vel_only = 0b110111000111
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, vel_only, 0, 0, 0, -3.0, 0, 0, 0, 0, 0, 0, 0
        )
        v = sim.wait_vehicle(1, lambda v: v.vn_m_s < -2.9, 5)
        assert abs(v.ve_m_s) < 0.1 and v.target_ned_m is None
        lat2, lon2, _ = pymap3d.ned2geodetic(15.0, 10.0, 0.0, *home)
        assert (
            c.command(mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat2, lon2, 12.0)
            == mav.MAV_RESULT_ACCEPTED
        )
        sim.wait_vehicle(
            1,
            lambda v: math.hypot(v.north_m - 15.0, v.east_m - 10.0) < 0.3 and abs(v.height_m - 12) < 0.3,
            10,
        )

        # Disarming in the air is refused.
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_FAILED

        assert c.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mav.MAV_RESULT_ACCEPTED
        c.recv("HEARTBEAT", 3, lambda m: m.custom_mode == 6, latest=True)
        c.recv("EXTENDED_SYS_STATE", 30, lambda m: m.landed_state == mav.MAV_LANDED_STATE_LANDING)
        c.recv("HEARTBEAT", 30, lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, latest=True)
        c.recv(
            "EXTENDED_SYS_STATE", 3, lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, latest=True
        )
        truth = sim.vehicle(1)
        assert not truth.armed and truth.landed
        assert math.hypot(truth.north_m - truth.home_north_m, truth.east_m - truth.home_east_m) < 0.5
        assert abs(truth.height_m) < 0.01
        assert any("Landed" in t for t in c.statustexts)


def test_prearm_checks_refuse_arming_before_gps_and_in_rtl(client_factory) -> None:
    cfg = fast_config(gps_warmup_s=60.0)
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_heartbeat()
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
        assert any(t.startswith("PreArm") for t in c.statustexts)
        gps = c.recv("GPS_RAW_INT", 2)
        assert gps.fix_type < 3
        sys_status = c.recv("SYS_STATUS", 2)
        assert not sys_status.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
        # Mode RTL is not armable, even when forced checks would pass otherwise.
        assert (
            c.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
            == mav.MAV_RESULT_ACCEPTED
        )
        assert not sim.vehicle(1).armed
        # A force-arm (param2 = 21196) skips the checks like ArduPilot.
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == mav.MAV_RESULT_ACCEPTED
        assert sim.vehicle(1).armed
