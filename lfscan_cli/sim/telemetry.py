"""Telemetry of one simulated copter: which messages stream at what interval, and how each is made.

Streams start at the configured rates (`SimConfig.rate_hz`) and change with SET_MESSAGE_INTERVAL and
REQUEST_DATA_STREAM as in ArduPilot; REQUEST_MESSAGE sends one at once. Every message is built from
the autopilot's state (its EKF estimate for positions, noisy GPS readings for GPS_RAW_INT).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.ardupilot import firmware_version
from lfscan_cli.sim.autopilot import AUTO, GUIDED, LAND, RTL, Autopilot
from lfscan_cli.sim.clock import SimClock
from lfscan_cli.sim.config import SimConfig
from lfscan_cli.sim.geo import exact_lla

_S = mav  # sensor bit names are long
SENSORS = (
    _S.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _S.MAV_SYS_STATUS_SENSOR_GPS
    | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _S.MAV_SYS_STATUS_AHRS
    | _S.MAV_SYS_STATUS_LOGGING
    | _S.MAV_SYS_STATUS_SENSOR_BATTERY
    | _S.MAV_SYS_STATUS_PREARM_CHECK
)
GPS_DEPENDENT = _S.MAV_SYS_STATUS_SENSOR_GPS | _S.MAV_SYS_STATUS_PREARM_CHECK | _S.MAV_SYS_STATUS_AHRS
GEOFENCE = _S.MAV_SYS_STATUS_GEOFENCE
EKF_GOOD_FLAGS = (
    mav.EKF_ATTITUDE
    | mav.EKF_VELOCITY_HORIZ
    | mav.EKF_VELOCITY_VERT
    | mav.EKF_POS_HORIZ_REL
    | mav.EKF_POS_HORIZ_ABS
    | mav.EKF_POS_VERT_ABS
    | mav.EKF_PRED_POS_HORIZ_REL
    | mav.EKF_PRED_POS_HORIZ_ABS
)
EKF_NO_GPS_FLAGS = mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_CONST_POS_MODE
EKF_GOOD_VARIANCE = 0.02
EKF_NO_GPS_VARIANCE = 1.2
CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mav.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
FLIGHT_SW_VERSION = firmware_version(4, 5, 7)
"""ArduCopter 4.5.7, official release: the identity the simulator reports."""
BOARD_VENDOR_ID, BOARD_PRODUCT_ID = 0x1209, 0x5740
UID_BASE = 0x4C46530000000000  # "LFS" and the system id
GIT_HASH = "1f2e3d4c"
INTERVAL_MIN_S = 0.002
"""The shortest interval SET_MESSAGE_INTERVAL may ask for (500 Hz)."""
GPS_SATELLITES = 12
COG_MIN_SPEED_M_S = 0.2
"""Below this ground speed course over ground is reported as 0 (it would be noise)."""
NEED_GPS = frozenset({"GLOBAL_POSITION_INT", "HOME_POSITION", "LOCAL_POSITION_NED", "GPS_RAW_INT"})
"""Messages REQUEST_MESSAGE refuses before the GPS fix (ArduPilot has nothing to send)."""

STREAMED = (
    "HEARTBEAT",
    "GLOBAL_POSITION_INT",
    "LOCAL_POSITION_NED",
    "ATTITUDE",
    "SYS_STATUS",
    "BATTERY_STATUS",
    "GPS_RAW_INT",
    "EXTENDED_SYS_STATE",
    "POSITION_TARGET_GLOBAL_INT",
    "VFR_HUD",
    "EKF_STATUS_REPORT",
    "HOME_POSITION",
    "SYSTEM_TIME",
)
MSG_NAMES: dict[int, str] = {getattr(mav, f"MAVLINK_MSG_ID_{n}"): n for n in (*STREAMED, "AUTOPILOT_VERSION")}
"""Message id -> name of every message the simulator can send on request."""

# Legacy REQUEST_DATA_STREAM groups as ArduPilot maps them.
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    mav.MAV_DATA_STREAM_RAW_SENSORS: ("GPS_RAW_INT",),
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "POSITION_TARGET_GLOBAL_INT"),
    mav.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mav.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mav.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mav.MAV_DATA_STREAM_EXTRA3: ("BATTERY_STATUS", "EKF_STATUS_REPORT", "SYSTEM_TIME", "EXTENDED_SYS_STATE"),
}
IGNORE_VEL = 0b111 << 3
_TARGET_MASK_POS = 0b111111000000  # POSITION_TARGET_GLOBAL_INT: no acceleration, yaw rate


class Telemetry:
    """The stream schedule of one vehicle and a builder for each message it sends."""

    def __init__(self, encoder: Any, ap: Autopilot, config: SimConfig, clock: SimClock) -> None:
        self.mav = encoder
        self.ap = ap
        self.cfg = config
        self.clock = clock
        self.sent = 0
        """Scheduled messages sent so far."""
        self.missed = 0
        """Scheduled messages skipped because the loop came too late for them."""
        # Message name -> [interval_s (0 = off), next_due].
        self.streams: dict[str, list[float]] = {}
        for name in STREAMED:
            r = config.initial_rate_hz(name)
            self.streams[name] = [1.0 / r if r > 0 else 0.0, clock.t0_mono]
        self.producers: dict[str, Callable[[float], None]] = {
            "HEARTBEAT": self.heartbeat,
            "GLOBAL_POSITION_INT": self.global_position,
            "LOCAL_POSITION_NED": self.local_position,
            "ATTITUDE": self.attitude,
            "SYS_STATUS": self.sys_status,
            "BATTERY_STATUS": self.battery_status,
            "GPS_RAW_INT": self.gps_raw,
            "EXTENDED_SYS_STATE": self.ext_sys_state,
            "POSITION_TARGET_GLOBAL_INT": self.position_target,
            "VFR_HUD": self.vfr_hud,
            "EKF_STATUS_REPORT": self.ekf_status,
            "HOME_POSITION": self.home_position,
            "SYSTEM_TIME": self.system_time,
            "AUTOPILOT_VERSION": self.autopilot_version,
        }

    def _default_interval(self, name: str) -> float:
        r = self.cfg.rate_hz(name)
        return 1.0 / r if r > 0 else 0.0

    # == the schedule ==================================================================================
    def next_due(self) -> float:
        """Monotonic time of the next message due (inf when every stream is off)."""
        best = math.inf
        for iv, due in self.streams.values():
            if iv > 0 and due < best:
                best = due
        return best

    def send_due(self, now: float) -> None:
        for name, st in self.streams.items():
            iv = st[0]
            if iv > 0 and st[1] <= now:
                self.producers[name](now)
                self.sent += 1
                # Keep the rate exact on average; after a long stall, do not burst (but count the
                # messages that were never sent: the simulator fell behind real time).
                st[1] += iv
                if st[1] < now - iv:
                    self.missed += int((now - st[1]) / iv)
                    st[1] = now + iv

    def send_now(self, name: str) -> None:
        """Send one message at once (a state change, a request)."""
        self.producers[name](self.clock.now)

    def set_interval(self, now: float, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL: < 0 off, 0 the default rate, else that interval; False if unknown."""
        name = MSG_NAMES.get(msg_id)
        if name is None or name not in self.streams:
            return False
        if interval_us < 0:
            self.streams[name][0] = 0.0
        elif interval_us == 0:
            self.streams[name][0] = self._default_interval(name)
        else:
            self.streams[name][0] = max(interval_us / 1e6, INTERVAL_MIN_S)
        self.streams[name][1] = now
        return True

    def interval_us(self, msg_id: int) -> int | None:
        """GET_MESSAGE_INTERVAL: the interval in us (-1 off), None if not streamed."""
        name = MSG_NAMES.get(msg_id)
        if name is None or name not in self.streams:
            return None
        iv = self.streams[name][0]
        return int(iv * 1e6) if iv > 0 else -1

    def requestable(self, msg_id: int) -> str | None:
        """The name of a message REQUEST_MESSAGE can send now, else None."""
        name = MSG_NAMES.get(msg_id)
        if name is None or name not in self.producers:
            return None
        if name in NEED_GPS and not self.ap.gps_ok:
            return None
        return name

    def request_data_stream(self, now: float, stream_id: int, rate_hz: float, start: bool) -> None:
        """REQUEST_DATA_STREAM: one legacy group (or all) at rate_hz, or off."""
        groups = list(DATA_STREAMS) if stream_id == mav.MAV_DATA_STREAM_ALL else [stream_id]
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                if not start or rate_hz == 0:
                    self.streams[name][0] = 0.0
                else:
                    self.streams[name][0] = 1.0 / rate_hz
                    self.streams[name][1] = now

    # == the messages ==================================================================================
    def heartbeat(self, now: float) -> None:
        ap = self.ap
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.mode in (GUIDED, RTL, LAND, AUTO):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if ap.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.failsafe or ap.batt_fs or ap.gcs_failsafe:
            state = mav.MAV_STATE_CRITICAL
        elif ap.armed:
            state = mav.MAV_STATE_ACTIVE
        else:
            state = mav.MAV_STATE_STANDBY
        self.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, ap.mode, state, 3
        )

    def global_position(self, now: float) -> None:
        ap = self.ap
        if not ap.ekf_ready(self.clock.now):
            return  # no EKF origin yet: ArduPilot sends no global position
        n, e, d = ap.est_position()
        lat, lon, alt = ap.to_lla(n, e, d)
        vn, ve, vd = ap.copter.velocity_ned
        hdg = int(math.degrees(ap.copter.yaw_rad) * 100) % 36000
        self.mav.global_position_int_send(
            self.clock.boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round((ap.home_ned_m[2] - d) * 1000)), int(round(vn * 100)), int(round(ve * 100)),
            int(round(vd * 100)), hdg,
        )  # fmt: skip

    def local_position(self, now: float) -> None:
        ap = self.ap
        if not ap.ekf_ready(self.clock.now):
            return
        n, e, d = ap.est_position()
        vn, ve, vd = ap.copter.velocity_ned
        h = ap.home_ned_m
        self.mav.local_position_ned_send(self.clock.boot_ms(now), n - h[0], e - h[1], d - h[2], vn, ve, vd)

    def attitude(self, now: float) -> None:
        c = self.ap.copter
        yaw = (c.yaw_rad + math.pi) % (2 * math.pi) - math.pi
        self.mav.attitude_send(self.clock.boot_ms(now), c.roll_rad, c.pitch_rad, yaw, 0.0, 0.0, 0.0)

    def sensors(self) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, health) bits, the geofence as ArduPilot reports it."""
        ap = self.ap
        present = enabled = SENSORS
        health = SENSORS
        if not ap.gps_ok:
            health &= ~GPS_DEPENDENT
        if ap.batt_fs:
            health &= ~mav.MAV_SYS_STATUS_SENSOR_BATTERY
        # ArduPilot: present when a fence type is set, enabled with FENCE_ENABLE, and healthy unless
        # breached. A GCS (MAVProxy) reads a missing health bit as "fence breach".
        if ap.fence_type:
            present |= GEOFENCE
        if ap.fence_enabled:
            enabled |= GEOFENCE
        if not (ap.fence_enabled and ap.fence_breached):
            health |= GEOFENCE
        return present, enabled, health

    def sys_status(self, now: float) -> None:
        b = self.ap.battery
        present, enabled, health = self.sensors()
        self.mav.sys_status_send(
            present, enabled, health, 150, int(b.voltage_v * 1000), int(b.current_a * 100),
            int(round(b.remaining_frac * 100)), 0, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def battery_status(self, now: float) -> None:
        b = self.ap.battery
        cell_mv = int(b.voltage_v * 1000 / b.cells)
        volts = [cell_mv] * b.cells + [65535] * (10 - b.cells)
        fault = mav.MAV_BATTERY_FAULT_DEEP_DISCHARGE if self.ap.battery_failed else 0
        self.mav.battery_status_send(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 32767, volts, int(b.current_a * 100),
            int(b.used_mah), int(b.energy_wh * 36), int(round(b.remaining_frac * 100)), 0, 0, (0, 0, 0, 0), 0, fault,
        )  # fmt: skip

    def gps_raw(self, now: float) -> None:
        ap = self.ap
        vn, ve, vd = ap.copter.velocity_ned
        tus = self.clock.time_us(now)
        if not ap.gps_ok:
            self.mav.gps_raw_int_send(tus, mav.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 65535, 65535, 0, 65535, 0)
            return
        n, e, d = ap.gps_reading()
        lat, lon, alt = ap.to_lla(n, e, d)
        speed = math.hypot(vn, ve)
        cog = int(math.degrees(math.atan2(ve, vn)) * 100) % 36000 if speed > COG_MIN_SPEED_M_S else 0
        self.mav.gps_raw_int_send(
            tus, mav.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), 80, 120, int(speed * 100), cog, GPS_SATELLITES, int(round(alt * 1000)),
            300, 500, 100, 0,
        )  # fmt: skip

    def ext_sys_state(self, now: float) -> None:
        self.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, self.ap.landed_state())

    def position_target(self, now: float) -> None:
        ap = self.ap
        if ap.mode != GUIDED or ap.target_ned_m is None or not ap.armed:
            return
        lat, lon, alt = exact_lla(ap.target_ned_m, ap.origin_lla)
        v = ap.target_vel_m_s or (0.0, 0.0, 0.0)
        mask = _TARGET_MASK_POS | (IGNORE_VEL if ap.target_vel_m_s is None else 0)
        self.mav.position_target_global_int_send(
            self.clock.boot_ms(now), mav.MAV_FRAME_GLOBAL_INT, mask, int(round(lat * 1e7)),
            int(round(lon * 1e7)), float(alt), v[0], v[1], v[2], 0.0, 0.0, 0.0, ap.yaw_target_rad or 0.0, 0.0,
        )  # fmt: skip

    def vfr_hud(self, now: float) -> None:
        ap = self.ap
        c = ap.copter
        vn, ve, vd = c.velocity_ned
        gs = math.hypot(vn, ve)
        throttle_pct = 0 if not ap.armed else (15 if ap.landed else 45)
        _, _, alt = ap.lla()
        self.mav.vfr_hud_send(gs, gs, int(math.degrees(c.yaw_rad)) % 360, throttle_pct, alt, -vd)

    def ekf_status(self, now: float) -> None:
        ok = self.ap.gps_ok
        flags = EKF_GOOD_FLAGS if ok else EKF_NO_GPS_FLAGS
        var = EKF_GOOD_VARIANCE if ok else EKF_NO_GPS_VARIANCE
        self.mav.ekf_status_report_send(flags, var, var, var, EKF_GOOD_VARIANCE, 0.0, 0.0)

    def home_position(self, now: float) -> None:
        ap = self.ap
        if not ap.ekf_ready(self.clock.now):
            return
        lat, lon, alt = ap.home_lla
        self.mav.home_position_send(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0.0, 0.0, 0.0,
            (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self.clock.time_us(now),
        )  # fmt: skip

    def system_time(self, now: float) -> None:
        self.mav.system_time_send(int(self.clock.unix_s(now) * 1e6), self.clock.boot_ms(now))

    def autopilot_version(self, now: float) -> None:
        sysid = self.ap.sysid
        self.mav.autopilot_version_send(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [ord(ch) for ch in GIT_HASH], [0] * 8, [0] * 8,
            BOARD_VENDOR_ID, BOARD_PRODUCT_ID, UID_BASE + sysid, [sysid] + [0] * 17,
        )  # fmt: skip
