"""One simulated ArduCopter: MAVLink protocol handling, flight modes, telemetry and logs.

Frames: truth in the simulator frame (NED metres from the reference home). LOCAL_POSITION_NED and
SET_POSITION_TARGET_LOCAL_NED use the vehicle's own EKF origin, which is its home (as ArduPilot sets
the origin at the first GPS fix). Global positions are WGS84 with altitudes AMSL.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import math
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pymap3d
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.ardupilot import (
    ARM_DISARM_FORCE_MAGIC,
    COPTER_MODE_NAMES,
    CopterMode,
    firmware_version,
    unix_to_gps,
)
from lfscan_cli.sim.config import FaultConfig, SimConfig
from lfscan_cli.sim.dataflash import DataFlashWriter, open_sim_log
from lfscan_cli.sim.link import Link, LinkFaults
from lfscan_cli.sim.params import default_params
from lfscan_cli.sim.physics import Battery, Copter, Limits, Terrain

STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE = (
    CopterMode.STABILIZE,
    CopterMode.ALT_HOLD,
    CopterMode.AUTO,
    CopterMode.GUIDED,
    CopterMode.LOITER,
    CopterMode.RTL,
    CopterMode.LAND,
    CopterMode.POSHOLD,
    CopterMode.BRAKE,
)
# The modes this simulator flies (others are refused as ArduCopter refuses a mode it cannot enter).
SUPPORTED_MODES = frozenset({STABILIZE, ALT_HOLD, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE})
MODE_NAMES = COPTER_MODE_NAMES  # every ArduCopter mode's name (also those the simulator does not fly)
ARMABLE_MODES = {STABILIZE, ALT_HOLD, GUIDED, LOITER, POSHOLD}
# Modes that hold position in the air without pilot input (no RC in the simulator).
HOLD_MODES = {STABILIZE, ALT_HOLD, LOITER, POSHOLD, BRAKE}

ACCEPTED = mav.MAV_RESULT_ACCEPTED
DENIED = mav.MAV_RESULT_DENIED
UNSUPPORTED = mav.MAV_RESULT_UNSUPPORTED
FAILED = mav.MAV_RESULT_FAILED
TEMP_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED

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
# ArduCopter 4.5.7, official release.
FLIGHT_SW_VERSION = firmware_version(4, 5, 7)

# Legacy REQUEST_DATA_STREAM groups as ArduPilot maps them.
DATA_STREAMS: dict[int, tuple[str, ...]] = {
    mav.MAV_DATA_STREAM_RAW_SENSORS: ("GPS_RAW_INT",),
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "POSITION_TARGET_GLOBAL_INT"),
    mav.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mav.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mav.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mav.MAV_DATA_STREAM_EXTRA3: ("BATTERY_STATUS", "EKF_STATUS_REPORT", "SYSTEM_TIME", "EXTENDED_SYS_STATE"),
}

# SET_POSITION_TARGET type_mask bits.
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_YAW = 1 << 10
VEL_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class VehicleTruth:
    """A snapshot of one simulated vehicle's true state (for tests and tools)."""

    sysid: int
    time_s: float
    """Seconds since the simulator started."""
    north_m: float
    """True position, metres north of the reference home (simulator frame)."""
    east_m: float
    down_m: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    """True altitude AMSL, metres."""
    height_m: float
    """Height above the vehicle's home, metres."""
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    yaw_deg: float
    mode: int
    """ArduCopter custom mode number."""
    mode_name: str
    armed: bool
    landed: bool
    landed_state: int
    """MAV_LANDED_STATE as in EXTENDED_SYS_STATE."""
    battery_frac: float
    """Remaining charge, 0..1."""
    battery_v: float
    home_north_m: float
    home_east_m: float
    home_down_m: float
    home_lat_deg: float
    home_lon_deg: float
    home_alt_m: float
    gps_ok: bool
    collisions: int
    commands: int
    """Commands (COMMAND_LONG/INT, SET_MODE, position targets) received so far."""
    target_ned_m: tuple[float, float, float] | None
    """Active position target in the simulator frame, if any."""


@dataclass
class Cmd:
    """COMMAND_LONG and COMMAND_INT in one shape (lat/lon in degrees, z in metres)."""

    command: int
    p1: float
    p2: float
    p3: float
    p4: float
    x: float
    y: float
    z: float
    frame: int
    is_int: bool
    src: tuple[int, int]
    target: tuple[int, int]


class SimVehicle:
    """One copter. Everything runs on the simulator thread; the public API is the Simulator's."""

    def __init__(
        self,
        sysid: int,
        config: SimConfig,
        origin_lla: tuple[float, float, float],
        terrain: Terrain,
        t0_mono: float,
        t0_unix: float,
        log_stem: Path | None,
    ):
        self.sysid = sysid
        self.cfg = config
        self.origin = origin_lla
        self.terrain = terrain
        self.t0_mono = t0_mono
        self.t0_unix = t0_unix
        fault = config.fault_of(sysid)
        self.fault = FaultConfig(**vars(fault))
        host = config.udp_host if config.transport == "udp" else config.tcp_host
        self.link = Link(
            sysid,
            config.transport,
            host,
            config.port_of(sysid),
            LinkFaults(fault, t0_mono, config.seed * 1000 + sysid),
        )
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.parsers: dict[Any, mav.MAVLink] = {}
        self.rng = random.Random(config.seed * 7919 + sysid)
        # Home and physics.
        off_n, off_e = config.offset_of(sysid)
        gd = terrain.ground_down_m(off_n, off_e)
        self.home = (off_n, off_e, gd)
        lat, lon, alt = pymap3d.ned2geodetic(off_n, off_e, gd, *origin_lla)
        self.home_lla = (float(lat), float(lon), float(alt))
        self.copter = Copter(
            off_n, off_e, gd, config.seed * 31 + sysid, config.wind_gust_m_s, config.wind_tau_s
        )
        self.battery = Battery(config.battery_capacity_mah, config.battery_cells, config.hover_current_a)
        self.params = default_params(config, sysid)
        self.param_names = list(self.params)
        self._apply_params()
        # Flight state.
        self.mode = STABILIZE
        self.armed = False
        self.landed = True
        self.guidance = "idle"  # idle | pos | vel | takeoff
        self.target: tuple[float, float, float] | None = None
        self.target_vel: tuple[float, float, float] | None = None
        self.vel_deadline = 0.0
        self.yaw_target: float | None = None
        self.speed_override: float | None = None
        self.hold: tuple[float, float, float] | None = None
        self.rtl_phase = ""
        self.rtl_alt_d = 0.0
        self.phase_since = 0.0
        self.touchdown_at: float | None = None
        self.armed_ground_since: float | None = None
        self.collisions = 0
        self.commands = 0
        self.gps_lost = False
        self.gps_lost_until: float | None = None
        self.failsafe = ""
        self.fence_breached = False
        self.batt_fs = 0
        self.battery_failed = False
        # Telemetry schedule: message name -> [interval_s (0 = off), next_due].
        self.streams: dict[str, list[float]] = {}
        for name in (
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
        ):
            r = config.rate_hz(name)
            self.streams[name] = [1.0 / r if r > 0 else 0.0, t0_mono]
        self._producers: dict[str, Callable[[float], None]] = {
            "HEARTBEAT": self._send_heartbeat,
            "GLOBAL_POSITION_INT": self._send_global_position,
            "LOCAL_POSITION_NED": self._send_local_position,
            "ATTITUDE": self._send_attitude,
            "SYS_STATUS": self._send_sys_status,
            "BATTERY_STATUS": self._send_battery_status,
            "GPS_RAW_INT": self._send_gps_raw,
            "EXTENDED_SYS_STATE": self._send_ext_sys_state,
            "POSITION_TARGET_GLOBAL_INT": self._send_position_target,
            "VFR_HUD": self._send_vfr_hud,
            "EKF_STATUS_REPORT": self._send_ekf_status,
            "HOME_POSITION": self._send_home_position,
            "SYSTEM_TIME": self._send_system_time,
            "AUTOPILOT_VERSION": self._send_autopilot_version,
        }
        self._deferred: list[tuple[float, int, Callable[[], None]]] = []
        self._defer_seq = 0
        self._lla_cache: tuple[float, tuple[float, float, float]] | None = None
        self._ekf_err = [0.0, 0.0, 0.0]
        self._now = t0_mono
        self.missions: dict[int, list[Any]] = {0: [], 1: [], 2: []}
        self._upload: dict[str, Any] | None = None
        # Logs.
        self.df: DataFlashWriter | None = None
        self.truth_f = None
        self.log_paths: tuple[Path, Path] | None = None
        if log_stem is not None:
            bin_path = log_stem.with_suffix(".BIN")
            truth_path = log_stem.with_suffix(".truth.jsonl")
            self.df = open_sim_log(bin_path, self.sysid)
            self.truth_f = open(truth_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()
            self.log_paths = (bin_path, truth_path)
            for name in self.param_names:
                v, _t = self.params[name]
                self.df.write_row("PARM", 0, name, v, v)
            self.df.write_row("MODE", 0, self.mode, self.mode, 0)
        self._next_log = t0_mono
        self._next_flush = t0_mono + 1.0

    # == pymavlink file interface: the MAVLink encoder writes packets here ========================
    def write(self, buf: bytes) -> None:
        self.link.send(self._now, buf)

    # == helpers =====================================================================================
    def t_s(self, now: float) -> float:
        return now - self.t0_mono

    def unix(self, now: float) -> float:
        return self.t0_unix + (now - self.t0_mono)

    def boot_ms(self, now: float) -> int:
        return int((now - self.t0_mono) * 1000.0) & 0xFFFFFFFF

    def time_us(self, now: float) -> int:
        return int((now - self.t0_mono) * 1e6)

    @property
    def gps_ok(self) -> bool:
        return not self.gps_lost and self._now - self.t0_mono >= self.cfg.gps_warmup_s

    def lla(self) -> tuple[float, float, float]:
        """True position as (lat, lon, alt AMSL), cached per physics step."""
        c = self._lla_cache
        if c is not None and c[0] == self._now:
            return c[1]
        p = self.copter
        lat, lon, alt = pymap3d.ned2geodetic(p.n, p.e, p.d, *self.origin)
        val = (float(lat), float(lon), float(alt))
        self._lla_cache = (self._now, val)
        return val

    def ned_from_lla(self, lat: float, lon: float, alt_amsl: float) -> tuple[float, float, float]:
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt_amsl, *self.origin)
        return float(n), float(e), float(d)

    def height_m(self) -> float:
        return self.home[2] - self.copter.d

    def landed_state(self) -> int:
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.guidance == "takeoff" and self.mode == GUIDED:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode == LAND or (self.mode == RTL and self.rtl_phase == "descend"):
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def statustext(self, severity: int, text: str) -> None:
        """Send STATUSTEXT (and log it as MSG)."""
        self.mav.statustext_send(severity, text[:50].encode("ascii", "replace"))
        if self.df is not None:
            self.df.write_row("MSG", self.time_us(self._now), text[:64])

    def _apply_params(self) -> None:
        p = {k: v for k, (v, _t) in self.params.items()}
        self.lim = Limits(
            speed_m_s=max(p["WPNAV_SPEED"], 20.0) / 100.0,
            speed_up_m_s=max(p["WPNAV_SPEED_UP"], 10.0) / 100.0,
            speed_down_m_s=max(p["WPNAV_SPEED_DN"], 10.0) / 100.0,
            accel_m_s2=max(p["WPNAV_ACCEL"], 50.0) / 100.0,
            accel_z_m_s2=max(p["WPNAV_ACCEL_Z"], 50.0) / 100.0,
            kp_xy=max(p["PSC_POSXY_P"], 0.1),
            kp_z=max(p["PSC_POSZ_P"], 0.1),
        )
        self.land_speed = max(p["LAND_SPEED"], 30.0) / 100.0
        self.land_speed_high = (
            p["LAND_SPEED_HIGH"] / 100.0 if p["LAND_SPEED_HIGH"] > 0 else self.lim.speed_down_m_s
        )
        self.land_alt_low = p["LAND_ALT_LOW"] / 100.0
        self.rtl_alt = p["RTL_ALT"] / 100.0
        self.rtl_loit = p["RTL_LOIT_TIME"] / 1000.0
        self.rtl_speed = p["RTL_SPEED"] / 100.0 if p["RTL_SPEED"] > 0 else None
        self.disarm_delay = p["DISARM_DELAY"]
        cap = p["BATT_CAPACITY"]
        if cap > 0:
            self.battery.capacity_mah = cap
        self.batt_low_mah = p["BATT_LOW_MAH"]
        self.batt_crt_mah = p["BATT_CRT_MAH"]
        self.fence = (p["FENCE_ENABLE"] > 0, int(p["FENCE_TYPE"]), p["FENCE_ALT_MAX"], p["FENCE_RADIUS"])

    # == receiving =====================================================================================
    def receive(self, now: float, chunk: bytes, source: Any) -> None:
        """Parse bytes from one source (a UDP socket or one TCP client); malformed input is skipped."""
        self._now = now
        parser = self.parsers.get(source)
        if parser is None:
            parser = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
            parser.robust_parsing = True
            self.parsers[source] = parser
        try:
            msgs = parser.parse_buffer(chunk) or []
        except Exception:  # noqa: BLE001 - garbage on the link must never stop the vehicle
            msgs = []
            _reset_parser(parser)
        if self.link.udp is not None:
            # A UDP datagram holds whole frames: never let a broken one swallow the next datagram.
            _reset_parser(parser)
        for m in msgs:
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if self.link.admit(now, m):
                self.handle(now, m)

    def handle_due(self, now: float) -> None:
        for m in self.link.due_in(now):
            self.handle(now, m)

    def handle(self, now: float, m: Any) -> None:
        """Dispatch one message; exceptions from odd field values are contained."""
        self._now = now
        ts = getattr(m, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            return
        if m.get_srcSystem() == self.sysid:
            return  # our own packets echoed back by a router
        fn = _HANDLERS.get(m.get_type())
        if fn is None:
            return
        try:
            fn(self, now, m)
        except Exception as e:  # noqa: BLE001 - a bad field must not kill the simulator thread
            self.statustext(mav.MAV_SEVERITY_WARNING, f"bad {m.get_type()}: {type(e).__name__}")

    # -- commands --------------------------------------------------------------------------------------
    def _on_command_long(self, now: float, m: Any) -> None:
        c = Cmd(
            m.command, m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, False, (m.get_srcSystem(), m.get_srcComponent()),
            (m.target_system, m.target_component),
        )  # fmt: skip
        self._command(now, c)

    def _on_command_int(self, now: float, m: Any) -> None:
        c = Cmd(
            m.command, m.param1, m.param2, m.param3, m.param4, m.x / 1e7, m.y / 1e7, m.z, m.frame, True,
            (m.get_srcSystem(), m.get_srcComponent()), (m.target_system, m.target_component),
        )  # fmt: skip
        self._command(now, c)

    def _command(self, now: float, c: Cmd) -> None:
        if c.target[1] not in (0, mav.MAV_COMP_ID_AUTOPILOT1):
            return  # for a camera, gimbal... of this system: not us
        self.commands += 1
        fn = _COMMANDS.get(c.command)
        result = UNSUPPORTED if fn is None else fn(self, now, c)
        self.mav.command_ack_send(c.command, result, 0, 0, c.src[0], c.src[1])
        if self.df is not None:
            xi = int(round(c.x * 1e7)) if c.is_int else 0
            yi = int(round(c.y * 1e7)) if c.is_int else 0
            self.df.write_row(
                "MAVC", self.time_us(now), c.target[0], c.target[1], c.src[0], c.src[1], c.frame,
                c.command, c.p1, c.p2, c.p3, c.p4, xi, yi, c.z, result, 0 if c.is_int else 1,
            )  # fmt: skip

    def _cmd_arm(self, now: float, c: Cmd) -> int:
        force = abs(c.p2 - ARM_DISARM_FORCE_MAGIC) < 0.5
        if c.p1 >= 0.5:
            if self.armed:
                return ACCEPTED
            reason = None if force else self.prearm_failure()
            if reason is not None:
                self.statustext(mav.MAV_SEVERITY_CRITICAL, reason)
                return FAILED
            self.arm(now)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "Disarm: not landed")
            return FAILED
        self.disarm(now, "GCS")
        return ACCEPTED

    def prearm_failure(self) -> str | None:
        """Why arming is refused, or None."""
        if self._now - self.t0_mono < self.cfg.gps_warmup_s:
            return "PreArm: EKF3 waiting for GPS config data"
        if self.gps_lost:
            return "PreArm: GPS 1: Bad fix"
        if self.mode not in ARMABLE_MODES:
            return "Arm: Mode not armable"
        if self.battery.remaining_frac * self.battery.capacity_mah <= self.batt_low_mah or self.batt_fs:
            return "PreArm: Battery 1 below minimum arming capacity"
        if self.terrain.occupied(self.copter.n, self.copter.e, self.copter.d - 0.05):
            return "PreArm: vehicle inside an obstacle"
        return None

    def arm(self, now: float) -> None:
        self.armed = True
        self.armed_ground_since = now
        self.touchdown_at = None
        self.guidance = "idle"
        self.target = None
        self.statustext(mav.MAV_SEVERITY_INFO, "Arming motors")
        self._event(10)
        self._send_heartbeat(now)  # clients see the new state without waiting for the 1 Hz beat

    def disarm(self, now: float, why: str) -> None:
        self.armed = False
        self.guidance = "idle"
        self.target = None
        self.target_vel = None
        self.armed_ground_since = None
        self.touchdown_at = None
        self.statustext(mav.MAV_SEVERITY_INFO, f"Disarming motors ({why})")
        self._event(11)
        self._send_heartbeat(now)

    def _event(self, ev_id: int) -> None:
        if self.df is not None:
            self.df.write_row("EV", self.time_us(self._now), ev_id)

    def _cmd_set_mode(self, now: float, c: Cmd) -> int:
        if not int(c.p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED
        return self.set_mode(now, int(c.p2), "GCS")

    def set_mode(self, now: float, mode: int, reason: str, rsn: int = 2) -> int:
        """Change flight mode as ArduCopter does; returns a MAV_RESULT."""
        if mode not in SUPPORTED_MODES:
            self.statustext(mav.MAV_SEVERITY_WARNING, f"Flight mode change failed ({mode})")
            return FAILED
        if mode == self.mode:
            return ACCEPTED
        c = self.copter
        if mode in (LOITER, POSHOLD, BRAKE, STABILIZE, ALT_HOLD):
            # Hold at the stopping point (where the vehicle can stop with its acceleration limit).
            a = self.lim.accel_m_s2
            sn = c.n + c.vn * abs(c.vn) / (2 * a)
            se = c.e + c.ve * abs(c.ve) / (2 * a)
            self.hold = (sn, se, c.d)
        elif mode == RTL:
            self._rtl_start(now)
        elif mode == LAND:
            self.hold = (c.n, c.e, c.d)
        elif mode == GUIDED:
            self.guidance = "idle"
            self.target = (c.n, c.e, c.d)
            self.target_vel = None
        self.mode = mode
        if mode != GUIDED:
            self.guidance = "idle"
        if self.df is not None:
            self.df.write_row("MODE", self.time_us(now), mode, mode, rsn)
        self._send_heartbeat(now)
        return ACCEPTED

    def _rtl_start(self, now: float) -> None:
        c = self.copter
        self.rtl_alt_d = min(self.home[2] - self.rtl_alt, c.d)  # max(RTL_ALT, current height)
        self.rtl_phase = "climb"
        self.phase_since = now

    def _cmd_takeoff(self, now: float, c: Cmd) -> int:
        if self.mode != GUIDED:
            self.statustext(mav.MAV_SEVERITY_WARNING, "Takeoff: mode is not GUIDED")
            return FAILED
        if not self.armed:
            return FAILED
        if not self.landed:
            return FAILED
        alt = c.z
        if c.is_int and c.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            alt = c.z - self.home_lla[2]
        if not alt > 0:
            alt = max(self.params["PILOT_TKOFF_ALT"][0] / 100.0, 1.0)
        n, e = self.copter.n, self.copter.e
        target = (n, e, self.terrain.ground_down_m(n, e) - alt)

        def apply() -> None:
            if self.mode == GUIDED and self.armed:
                self.guidance = "takeoff"
                self.target = target
                self.target_vel = None
                self.armed_ground_since = None

        self._defer(now, apply, "takeoff", target)
        return ACCEPTED

    def _cmd_rtl(self, now: float, c: Cmd) -> int:
        return self.set_mode(now, RTL, "GCS")

    def _cmd_land(self, now: float, c: Cmd) -> int:
        return self.set_mode(now, LAND, "GCS")

    def _cmd_reposition(self, now: float, c: Cmd) -> int:
        change_mode = int(c.p2) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if self.mode != GUIDED:
            # As ArduCopter: outside GUIDED only with MAV_DO_REPOSITION_FLAGS_CHANGE_MODE set.
            if not change_mode:
                return DENIED
            if self.landed:
                return DENIED
            self.set_mode(now, GUIDED, "GCS")
        if not self.armed or self.landed:
            return DENIED
        if math.isnan(c.x) or math.isnan(c.y) or (c.x == 0 and c.y == 0):
            return DENIED
        tgt = self._global_to_ned(c.x, c.y, c.z, c.frame)
        if tgt is None:
            return UNSUPPORTED
        speed = c.p1 if c.p1 > 0 else None
        yaw = None if math.isnan(c.p4) else math.radians(c.p4)
        self._defer(now, lambda: self._set_pos_target(tgt, None, yaw, speed), "reposition", tgt)
        return ACCEPTED

    def _cmd_change_speed(self, now: float, c: Cmd) -> int:
        if c.p2 > 0:
            self.speed_override = c.p2
        return ACCEPTED

    def _cmd_condition_yaw(self, now: float, c: Cmd) -> int:
        yaw = math.radians(c.p1)
        if c.p4 >= 0.5:  # relative
            direction = -1.0 if c.p3 < 0 else 1.0
            yaw = self.copter.yaw_rad + direction * yaw
        self.yaw_target = yaw % (2 * math.pi)
        return ACCEPTED

    def _cmd_set_message_interval(self, now: float, c: Cmd) -> int:
        name = _MSG_NAMES.get(int(c.p1))
        if name is None or name not in self.streams:
            return FAILED
        interval_us = c.p2
        if interval_us < 0:
            self.streams[name][0] = 0.0
        elif interval_us == 0:
            r = self.cfg.rate_hz(name)
            self.streams[name][0] = 1.0 / r if r > 0 else 0.0
        else:
            self.streams[name][0] = max(interval_us / 1e6, 0.002)
        self.streams[name][1] = now
        return ACCEPTED

    def _cmd_get_message_interval(self, now: float, c: Cmd) -> int:
        name = _MSG_NAMES.get(int(c.p1))
        if name is None or name not in self.streams:
            return FAILED
        iv = self.streams[name][0]
        self.mav.message_interval_send(int(c.p1), int(iv * 1e6) if iv > 0 else -1)
        return ACCEPTED

    def _cmd_request_message(self, now: float, c: Cmd) -> int:
        name = _MSG_NAMES.get(int(c.p1))
        if name is None or name not in self._producers:
            return FAILED
        if (
            name in ("GLOBAL_POSITION_INT", "HOME_POSITION", "LOCAL_POSITION_NED", "GPS_RAW_INT")
            and not self.gps_ok
        ):
            return FAILED
        # The ack goes first as ArduPilot does; send the message right after it.
        self._defer(now, lambda: self._producers[name](self._now), None, None, delay_s=0.0)
        return ACCEPTED

    def _cmd_autopilot_caps(self, now: float, c: Cmd) -> int:
        self._defer(now, lambda: self._send_autopilot_version(self._now), None, None, delay_s=0.0)
        return ACCEPTED

    def _cmd_get_home(self, now: float, c: Cmd) -> int:
        if not self.gps_ok:
            return FAILED
        self._defer(now, lambda: self._send_home_position(self._now), None, None, delay_s=0.0)
        return ACCEPTED

    def _cmd_set_home(self, now: float, c: Cmd) -> int:
        cp = self.copter
        if c.p1 >= 0.5:
            self.home = (cp.n, cp.e, cp.d)
        else:
            tgt = self._global_to_ned(c.x, c.y, c.z, c.frame if c.is_int else mav.MAV_FRAME_GLOBAL)
            if tgt is None:
                return UNSUPPORTED
            self.home = tgt
        lat, lon, alt = pymap3d.ned2geodetic(*self.home, *self.origin)
        self.home_lla = (float(lat), float(lon), float(alt))
        self._send_home_position(now)
        return ACCEPTED

    def _cmd_mission_start(self, now: float, c: Cmd) -> int:
        self.statustext(mav.MAV_SEVERITY_WARNING, "Missions are not supported by the lfscan simulator")
        return FAILED

    def _cmd_loiter_unlim(self, now: float, c: Cmd) -> int:
        return self.set_mode(now, LOITER, "GCS")

    def _cmd_request_protocol_version(self, now: float, c: Cmd) -> int:
        return UNSUPPORTED

    def _global_to_ned(
        self, lat: float, lon: float, z: float, frame: int
    ) -> tuple[float, float, float] | None:
        """A global target to the simulator frame; altitude by frame (AMSL, relative to home, terrain)."""
        if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            alt = z
        elif frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = self.home_lla[2] + z
        elif frame in (mav.MAV_FRAME_GLOBAL_TERRAIN_ALT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            n, e, _ = self.ned_from_lla(lat, lon, self.home_lla[2])
            ground_alt = self.origin[2] - self.terrain.ground_down_m(n, e)
            alt = ground_alt + z
        else:
            return None
        return self.ned_from_lla(lat, lon, alt)

    # -- deferred (response delay) ------------------------------------------------------------------
    def _defer(
        self,
        now: float,
        fn: Callable[[], None],
        what: str | None,
        target: tuple[float, float, float] | None,
        delay_s: float | None = None,
    ) -> None:
        """Run fn after the response delay (motion commands) or at the next loop turn (delay_s=0)."""
        delay = self.cfg.response_delay_s if delay_s is None else delay_s
        recv_unix = self.unix(now)

        def run() -> None:
            fn()
            if what is not None:
                self._truth_cmd(what, recv_unix, target)

        self._defer_seq += 1
        heapq.heappush(self._deferred, (now + delay, self._defer_seq, run))

    def next_deferred(self) -> float | None:
        return self._deferred[0][0] if self._deferred else None

    def run_deferred(self, now: float) -> None:
        while self._deferred and self._deferred[0][0] <= now:
            _, _, fn = heapq.heappop(self._deferred)
            self._now = now
            fn()

    # -- position targets ---------------------------------------------------------------------------
    def _set_pos_target(
        self,
        pos: tuple[float, float, float] | None,
        vel: tuple[float, float, float] | None,
        yaw: float | None,
        speed: float | None = None,
    ) -> None:
        if self.mode != GUIDED or not self.armed:
            return
        if pos is None and vel is None:
            if yaw is not None:
                self.yaw_target = yaw
            return
        if pos is not None:
            self.guidance = "pos"
            self.target = pos
            self.target_vel = vel
        else:
            self.guidance = "vel"
            self.target = None
            self.target_vel = vel
            self.vel_deadline = self._now + VEL_TIMEOUT_S
        if yaw is not None:
            self.yaw_target = yaw % (2 * math.pi)
        if speed is not None:
            self.speed_override = speed

    def _on_set_position_target_local_ned(self, now: float, m: Any) -> None:
        self.commands += 1
        if self.mode != GUIDED:
            return
        mask = m.type_mask
        pos = None if mask & IGNORE_POS == IGNORE_POS else (m.x, m.y, m.z)
        vel = None if mask & IGNORE_VEL == IGNORE_VEL else (m.vx, m.vy, m.vz)
        yaw = None if mask & IGNORE_YAW else m.yaw
        c = self.copter
        frame = m.coordinate_frame
        if frame in (mav.MAV_FRAME_LOCAL_NED,):
            if pos is not None:
                pos = (self.home[0] + pos[0], self.home[1] + pos[1], self.home[2] + pos[2])
        elif frame in (mav.MAV_FRAME_LOCAL_OFFSET_NED,):
            if pos is not None:
                pos = (c.n + pos[0], c.e + pos[1], c.d + pos[2])
        elif frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_BODY_FRD):
            cy, sy = math.cos(c.yaw_rad), math.sin(c.yaw_rad)
            if pos is not None:
                pos = (c.n + cy * pos[0] - sy * pos[1], c.e + sy * pos[0] + cy * pos[1], c.d + pos[2])
            if vel is not None:
                vel = (cy * vel[0] - sy * vel[1], sy * vel[0] + cy * vel[1], vel[2])
        else:
            return
        if pos is not None and any(math.isnan(v) for v in pos):
            return
        self._log_guided_target(now, pos, vel)
        self._defer(now, lambda: self._set_pos_target(pos, vel, yaw), "local_ned", pos)

    def _on_set_position_target_global_int(self, now: float, m: Any) -> None:
        self.commands += 1
        if self.mode != GUIDED:
            return
        mask = m.type_mask
        pos = None
        if mask & IGNORE_POS != IGNORE_POS:
            pos = self._global_to_ned(m.lat_int / 1e7, m.lon_int / 1e7, m.alt, m.coordinate_frame)
            if pos is None:
                return
        vel = None if mask & IGNORE_VEL == IGNORE_VEL else (m.vx, m.vy, m.vz)
        yaw = None if mask & IGNORE_YAW else m.yaw
        self._log_guided_target(now, pos, vel)
        self._defer(now, lambda: self._set_pos_target(pos, vel, yaw), "global_int", pos)

    def _log_guided_target(
        self, now: float, pos: tuple[float, float, float] | None, vel: tuple[float, float, float] | None
    ) -> None:
        """GUIP when a GUIDED target is received: Type 0 position, 1 velocity, 2 both; NED m from home."""
        if self.df is None:
            return
        h = self.home
        p = (pos[0] - h[0], pos[1] - h[1], pos[2] - h[2]) if pos is not None else (math.nan,) * 3
        v = vel or (0.0, 0.0, 0.0)
        kind = 2 if pos is not None and vel is not None else (0 if pos is not None else 1)
        self.df.write_row("GUIP", self.time_us(now), kind, *p, 0, *v, 0.0, 0.0, 0.0)

    def _on_set_mode(self, now: float, m: Any) -> None:
        self.commands += 1
        if not m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = DENIED
        else:
            result = self.set_mode(now, int(m.custom_mode), "GCS")
        self.mav.command_ack_send(
            mav.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
        )

    # -- parameters -----------------------------------------------------------------------------------
    def _send_param(self, name: str) -> None:
        v, t = self.params[name]
        self.mav.param_value_send(
            name.encode(), float(v), t, len(self.param_names), self.param_names.index(name)
        )

    def _on_param_request_list(self, now: float, m: Any) -> None:
        for name in self.param_names:
            self._send_param(name)

    def _on_param_request_read(self, now: float, m: Any) -> None:
        if m.param_index >= 0:
            if m.param_index < len(self.param_names):
                self._send_param(self.param_names[m.param_index])
            return
        name = _pid(m.param_id)
        if name in self.params:
            self._send_param(name)

    def _on_param_set(self, now: float, m: Any) -> None:
        name = _pid(m.param_id)
        if name not in self.params or math.isnan(m.param_value) or math.isinf(m.param_value):
            return
        _, t = self.params[name]
        value = float(m.param_value)
        if t != mav.MAV_PARAM_TYPE_REAL32:
            value = float(int(round(value)))
        self.params[name] = (value, t)
        self._apply_params()
        self._send_param(name)
        if self.df is not None:
            self.df.write_row("PARM", self.time_us(now), name, value, value)

    # -- missions (stored, not flown) -------------------------------------------------------------------
    def _on_mission_request_list(self, now: float, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        items = self.missions.get(mt, [])
        self.mav.mission_count_send(m.get_srcSystem(), m.get_srcComponent(), len(items), mt)

    def _on_mission_request_int(self, now: float, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        items = self.missions.get(mt, [])
        if m.seq >= len(items):
            self.mav.mission_ack_send(
                m.get_srcSystem(), m.get_srcComponent(), mav.MAV_MISSION_INVALID_SEQUENCE, mt
            )
            return
        it = items[m.seq]
        self.mav.mission_item_int_send(
            m.get_srcSystem(), m.get_srcComponent(), m.seq, it.frame, it.command, 0, it.autocontinue,
            it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, mt,
        )  # fmt: skip

    def _on_mission_count(self, now: float, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        src = (m.get_srcSystem(), m.get_srcComponent())
        if m.count == 0:
            self.missions[mt] = []
            self.mav.mission_ack_send(src[0], src[1], mav.MAV_MISSION_ACCEPTED, mt)
            return
        self._upload = {"type": mt, "count": m.count, "items": [], "src": src}
        self.mav.mission_request_int_send(src[0], src[1], 0, mt)

    def _on_mission_item(self, now: float, m: Any) -> None:
        up = self._upload
        mt = getattr(m, "mission_type", 0)
        if up is None or up["type"] != mt:
            self.mav.mission_ack_send(m.get_srcSystem(), m.get_srcComponent(), mav.MAV_MISSION_DENIED, mt)
            return
        if m.seq != len(up["items"]):
            self.mav.mission_request_int_send(up["src"][0], up["src"][1], len(up["items"]), mt)
            return
        if m.get_type() == "MISSION_ITEM":  # float lat/lon: store as the INT form
            m.x, m.y = int(m.x * 1e7), int(m.y * 1e7)
        up["items"].append(m)
        if len(up["items"]) < up["count"]:
            self.mav.mission_request_int_send(up["src"][0], up["src"][1], len(up["items"]), mt)
        else:
            self.missions[mt] = up["items"]
            self._upload = None
            self.mav.mission_ack_send(up["src"][0], up["src"][1], mav.MAV_MISSION_ACCEPTED, mt)

    def _on_mission_clear_all(self, now: float, m: Any) -> None:
        mt = getattr(m, "mission_type", 0)
        if mt == mav.MAV_MISSION_TYPE_ALL:
            self.missions = {0: [], 1: [], 2: []}
        else:
            self.missions[mt] = []
        self.mav.mission_ack_send(m.get_srcSystem(), m.get_srcComponent(), mav.MAV_MISSION_ACCEPTED, mt)

    def _on_mission_set_current(self, now: float, m: Any) -> None:
        pass

    # -- streams, timesync ---------------------------------------------------------------------------
    def _on_request_data_stream(self, now: float, m: Any) -> None:
        groups = list(DATA_STREAMS) if m.req_stream_id == mav.MAV_DATA_STREAM_ALL else [m.req_stream_id]
        for g in groups:
            for name in DATA_STREAMS.get(g, ()):
                if m.start_stop == 0 or m.req_message_rate == 0:
                    self.streams[name][0] = 0.0
                else:
                    self.streams[name][0] = 1.0 / m.req_message_rate
                    self.streams[name][1] = now

    def _on_timesync(self, now: float, m: Any) -> None:
        if m.tc1 == 0:
            self.mav.timesync_send(int(self.unix(now) * 1e9), m.ts1, m.get_srcSystem(), m.get_srcComponent())

    # == stepping ======================================================================================
    def step(self, now: float, dt: float) -> None:
        """One physics step of dt seconds at monotonic time now."""
        self._now = now
        t = now - self.t0_mono
        self._time_faults(now, t)
        self.run_deferred(now)
        c = self.copter
        prev = (c.n, c.e, c.d)
        flying = self.armed and not self.landed
        if self.armed and self.landed:
            self._on_ground_armed(now)
        elif not self.armed and not self.landed:
            # Motors off in the air: free fall (forced disarm).
            c.vd = min(c.vd + 9.81 * dt, 30.0)
            c.d += c.vd * dt
        if self.armed and not self.landed:
            self._fly(now, dt)
        # Ground contact and collisions.
        if not self.landed:
            ground = self.terrain.ground_down_m(c.n, c.e)
            prev_ground = self.terrain.ground_down_m(prev[0], prev[1])
            if (
                c.d >= ground
                and prev[2] <= ground + 1e-6
                and (abs(ground - prev_ground) < 1e-6 or prev[2] <= ground)
            ):
                c.d = ground
                self._touchdown(now)
            elif self.terrain.occupied(c.n, c.e, c.d) or c.d > ground:
                self._collision(now, prev)
        self._battery(now, dt, flying)
        if flying:
            self._fence(now)
        # EKF error: a slow random walk, bounded by its standard deviation.
        s = self.cfg.position_noise_m
        if s > 0:
            a = math.exp(-dt / 5.0)
            b = s * math.sqrt(1 - a * a)
            g = self.rng.gauss
            self._ekf_err = [
                a * self._ekf_err[0] + b * g(0, 1),
                a * self._ekf_err[1] + b * g(0, 1),
                a * self._ekf_err[2] + b * g(0, 1),
            ]

    def _time_faults(self, now: float, t: float) -> None:
        f = self.fault
        if f.battery_failure_at_s is not None and not self.battery_failed and t >= f.battery_failure_at_s:
            self.fail_battery(f.capacity_after_frac)
        if (
            f.gps_loss_at_s is not None
            and t >= f.gps_loss_at_s
            and not self.gps_lost
            and self.gps_lost_until is None
        ):
            dur = f.gps_loss_duration_s
            self.lose_gps(now, dur)
        if self.gps_lost and self.gps_lost_until is not None and now >= self.gps_lost_until:
            self.gps_lost = False
            self.statustext(mav.MAV_SEVERITY_INFO, "GPS 1: fix regained")
            if self.failsafe == "ekf":
                self.failsafe = ""

    def fail_battery(self, capacity_frac: float) -> None:
        """Drop the remaining charge to capacity_frac of nominal."""
        self.battery_failed = True
        self.battery.fail(capacity_frac)
        self.statustext(mav.MAV_SEVERITY_CRITICAL, f"Battery 1 failure: {capacity_frac * 100:.0f}% left")

    def lose_gps(self, now: float, duration_s: float | None) -> None:
        """Lose GPS fix for duration_s (None = for good); in flight the EKF failsafe lands."""
        self.gps_lost = True
        self.gps_lost_until = None if duration_s is None else now + duration_s
        if self.gps_lost_until is None:
            self.gps_lost_until = math.inf
        self.statustext(mav.MAV_SEVERITY_CRITICAL, "GPS 1: lost fix")
        if self.armed and not self.landed and self.mode not in (LAND,):
            self.failsafe = "ekf"
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "EKF Failsafe: changed to LAND Mode")
            self.set_mode(now, LAND, "EKF failsafe", rsn=17)
            self._err(16, 2)

    def _err(self, subsys: int, code: int) -> None:
        if self.df is not None:
            self.df.write_row("ERR", self.time_us(self._now), subsys, code)

    def _on_ground_armed(self, now: float) -> None:
        c = self.copter
        if self.mode == GUIDED and self.guidance in ("takeoff", "pos") and self.target is not None:
            if self.target[2] < self.terrain.ground_down_m(c.n, c.e) - 0.2:
                self.landed = False
                self.touchdown_at = None
                self.armed_ground_since = None
                self._send_ext_sys_state(now)
                return
        if self.mode in (LAND, RTL):
            if self.touchdown_at is None:
                self.touchdown_at = now
            if now - self.touchdown_at >= self.cfg.land_disarm_s:
                self.disarm(now, "landed")
            return
        if self.armed_ground_since is None:
            self.armed_ground_since = now
        if self.disarm_delay > 0 and now - self.armed_ground_since >= self.disarm_delay:
            self.disarm(now, "auto disarm")

    def _fly(self, now: float, dt: float) -> None:
        c = self.copter
        lim = self.lim
        if self.speed_override is not None and self.mode == GUIDED:
            lim = dataclasses.replace(lim, speed_m_s=self.speed_override)
        pos = vel = None
        descend = None
        yaw = self.yaw_target
        if self.mode == GUIDED:
            if self.guidance == "vel":
                if now > self.vel_deadline:
                    # ArduCopter stops when velocity commands stop coming.
                    self.guidance = "pos"
                    self.target = (c.n, c.e, c.d)
                    self.target_vel = None
                    pos = self.target
                else:
                    vel = self.target_vel
            elif self.target is not None:
                pos, vel = self.target, self.target_vel
                if self.guidance == "takeoff" and abs(c.d - self.target[2]) < 0.1:
                    self.guidance = "pos"
            else:
                self.target = (c.n, c.e, c.d)
                pos = self.target
        elif self.mode in HOLD_MODES:
            pos = self.hold or (c.n, c.e, c.d)
        elif self.mode == LAND:
            pos = self.hold or (c.n, c.e, c.d)
            descend = self._land_speed()
        elif self.mode == RTL:
            if self.rtl_speed is not None:
                lim = dataclasses.replace(lim, speed_m_s=self.rtl_speed)
            pos, descend = self._rtl(now)
            yaw = None
        # No gusts right at the ground: they would bounce a copter that is lifting off or touching down.
        gusty = self.terrain.ground_down_m(c.n, c.e) - c.d > 1.0
        c.step(dt, lim, pos=pos, vel=vel, descend_m_s=descend, yaw_target_rad=yaw, flying=gusty)

    def _land_speed(self) -> float:
        c = self.copter
        h = self.terrain.ground_down_m(c.n, c.e) - c.d
        return self.land_speed_high if h > self.land_alt_low else self.land_speed

    def _rtl(self, now: float) -> tuple[tuple[float, float, float], float | None]:
        c = self.copter
        hn, he, _ = self.home
        ph = self.rtl_phase
        if ph == "climb":
            if c.d <= self.rtl_alt_d + 0.2:
                self.rtl_phase, self.phase_since = "return", now
            return (c.n, c.e, self.rtl_alt_d), None
        if ph == "return":
            if math.hypot(c.n - hn, c.e - he) < 0.3 and math.hypot(c.vn, c.ve) < 0.2:
                self.rtl_phase, self.phase_since = "loiter", now
            return (hn, he, self.rtl_alt_d), None
        if ph == "loiter":
            if now - self.phase_since >= self.rtl_loit:
                self.rtl_phase, self.phase_since = "descend", now
            return (hn, he, self.rtl_alt_d), None
        return (hn, he, c.d), self._land_speed()

    def _touchdown(self, now: float) -> None:
        was_flying = not self.landed
        self.landed = True
        self.copter.stop_dead()
        self.guidance = "idle"
        self.target = None
        self.target_vel = None
        if was_flying:
            self.touchdown_at = now
            self.armed_ground_since = now
            self.statustext(mav.MAV_SEVERITY_INFO, "Landed")
            self._event(18)
            self._send_ext_sys_state(now)  # the landed state as soon as it changes

    def _collision(self, now: float, prev: tuple[float, float, float]) -> None:
        c = self.copter
        c.n, c.e, c.d = prev
        c.stop_dead()
        self.collisions += 1
        cell = self.terrain.cell(c.n, c.e, c.d)
        self.hold = (c.n, c.e, c.d)
        if self.mode == GUIDED:
            self.guidance = "pos"
            self.target = (c.n, c.e, c.d)
            self.target_vel = None
        elif self.mode == RTL:
            # Like a pilot would: give up the return and hold where it is.
            self.set_mode(now, BRAKE, "collision")
        if self.collisions == 1 or self.collisions % 25 == 0:
            where = f" near voxel {cell}" if cell is not None else ""
            self.statustext(mav.MAV_SEVERITY_CRITICAL, f"Crash: collision with obstacle{where}")
            self._err(12, 1)

    def _battery(self, now: float, dt: float, flying: bool) -> None:
        c = self.copter
        acc = math.sqrt(c.an * c.an + c.ae * c.ae + c.ad * c.ad)
        self.battery.step(dt, self.armed, flying, acc, -c.vd, math.hypot(c.vn, c.ve))
        if not flying:
            return
        left_mah = self.battery.remaining_frac * self.battery.capacity_mah
        if self.batt_fs < 2 and left_mah <= self.batt_crt_mah:
            self.batt_fs = 2
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "Battery 1 is critical! Landing")
            if self.mode != LAND:
                self.set_mode(now, LAND, "battery failsafe", rsn=10)
            self._err(6, 2)
        elif self.batt_fs < 1 and left_mah <= self.batt_low_mah:
            self.batt_fs = 1
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "Battery 1 is low! Returning to launch")
            if self.mode not in (RTL, LAND):
                self.set_mode(now, RTL, "battery failsafe", rsn=10)
            self._err(6, 1)

    def _fence(self, now: float) -> None:
        enabled, ftype, alt_max, radius = self.fence
        if not enabled or self.fence_breached or self.mode in (RTL, LAND):
            return
        c = self.copter
        high = bool(ftype & 1) and self.height_m() > alt_max
        far = bool(ftype & 2) and math.hypot(c.n - self.home[0], c.e - self.home[1]) > radius
        if high or far:
            self.fence_breached = True
            self.statustext(mav.MAV_SEVERITY_CRITICAL, "Fence breach: returning to launch")
            self.set_mode(now, RTL, "fence", rsn=11)
            self._err(9, 1)

    # == telemetry =====================================================================================
    def next_telemetry(self) -> float:
        best = math.inf
        for iv, due in self.streams.values():
            if iv > 0 and due < best:
                best = due
        return best

    def send_due(self, now: float) -> None:
        self._now = now
        for name, st in self.streams.items():
            iv = st[0]
            if iv > 0 and st[1] <= now:
                self._producers[name](now)
                # Keep the rate exact on average; after a long stall, do not burst.
                st[1] += iv
                if st[1] < now - iv:
                    st[1] = now + iv

    def _send_heartbeat(self, now: float) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in (GUIDED, RTL, LAND, AUTO):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.failsafe or self.batt_fs:
            state = mav.MAV_STATE_CRITICAL
        elif self.armed:
            state = mav.MAV_STATE_ACTIVE
        else:
            state = mav.MAV_STATE_STANDBY
        self.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, state, 3
        )

    def _est_position(self) -> tuple[float, float, float]:
        """EKF position estimate (simulator frame): truth plus a small slowly varying error."""
        c = self.copter
        e = self._ekf_err
        return c.n + e[0], c.e + e[1], c.d + e[2]

    def _send_global_position(self, now: float) -> None:
        if not self._now - self.t0_mono >= self.cfg.gps_warmup_s:
            return  # no EKF origin yet: ArduPilot sends no global position
        n, e, d = self._est_position()
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *self.origin)
        vn, ve, vd = self.copter.velocity_ned
        hdg = int(math.degrees(self.copter.yaw_rad) * 100) % 36000
        self.mav.global_position_int_send(
            self.boot_ms(now), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round((self.home[2] - d) * 1000)), int(round(vn * 100)), int(round(ve * 100)),
            int(round(vd * 100)), hdg,
        )  # fmt: skip

    def _send_local_position(self, now: float) -> None:
        if not self._now - self.t0_mono >= self.cfg.gps_warmup_s:
            return
        n, e, d = self._est_position()
        vn, ve, vd = self.copter.velocity_ned
        h = self.home
        self.mav.local_position_ned_send(self.boot_ms(now), n - h[0], e - h[1], d - h[2], vn, ve, vd)

    def _send_attitude(self, now: float) -> None:
        c = self.copter
        yaw = (c.yaw_rad + math.pi) % (2 * math.pi) - math.pi
        self.mav.attitude_send(self.boot_ms(now), c.roll_rad, c.pitch_rad, yaw, 0.0, 0.0, 0.0)

    def _sensor_health(self) -> int:
        health = SENSORS
        if not self.gps_ok:
            health &= ~GPS_DEPENDENT
        if self.batt_fs:
            health &= ~mav.MAV_SYS_STATUS_SENSOR_BATTERY
        return health

    def _send_sys_status(self, now: float) -> None:
        b = self.battery
        self.mav.sys_status_send(
            SENSORS, SENSORS, self._sensor_health(), 150, int(b.voltage_v * 1000), int(b.current_a * 100),
            int(round(b.remaining_frac * 100)), 0, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def _send_battery_status(self, now: float) -> None:
        b = self.battery
        cell_mv = int(b.voltage_v * 1000 / b.cells)
        volts = [cell_mv] * b.cells + [65535] * (10 - b.cells)
        fault = mav.MAV_BATTERY_FAULT_DEEP_DISCHARGE if self.battery_failed else 0
        self.mav.battery_status_send(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 32767, volts, int(b.current_a * 100),
            int(b.used_mah), int(b.energy_wh * 36), int(round(b.remaining_frac * 100)), 0, 0, (0, 0, 0, 0), 0, fault,
        )  # fmt: skip

    def _gps_reading(self) -> tuple[float, float, float]:
        s = self.cfg.gps_noise_m
        c = self.copter
        g = self.rng.gauss
        return c.n + g(0, s), c.e + g(0, s), c.d + g(0, 1.5 * s)

    def _send_gps_raw(self, now: float) -> None:
        c = self.copter
        vn, ve, vd = c.velocity_ned
        if not self.gps_ok:
            self.mav.gps_raw_int_send(self.time_us(now), 1, 0, 0, 0, 65535, 65535, 0, 65535, 0)
            return
        n, e, d = self._gps_reading()
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *self.origin)
        speed = math.hypot(vn, ve)
        cog = int(math.degrees(math.atan2(ve, vn)) * 100) % 36000 if speed > 0.2 else 0
        self.mav.gps_raw_int_send(
            self.time_us(now), mav.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), 80, 120, int(speed * 100), cog, 12, int(round(alt * 1000)), 300, 500, 100, 0,
        )  # fmt: skip

    def _send_ext_sys_state(self, now: float) -> None:
        self.mav.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state())

    def _send_position_target(self, now: float) -> None:
        if self.mode != GUIDED or self.target is None or not self.armed:
            return
        lat, lon, alt = pymap3d.ned2geodetic(*self.target, *self.origin)
        v = self.target_vel or (0.0, 0.0, 0.0)
        mask = 0b111111000000 | (IGNORE_VEL if self.target_vel is None else 0)
        self.mav.position_target_global_int_send(
            self.boot_ms(now), mav.MAV_FRAME_GLOBAL_INT, mask, int(round(lat * 1e7)), int(round(lon * 1e7)),
            float(alt), v[0], v[1], v[2], 0.0, 0.0, 0.0, self.yaw_target or 0.0, 0.0,
        )  # fmt: skip

    def _send_vfr_hud(self, now: float) -> None:
        c = self.copter
        vn, ve, vd = c.velocity_ned
        gs = math.hypot(vn, ve)
        thr = 0 if not self.armed else (15 if self.landed else 45)
        _, _, alt = self.lla()
        self.mav.vfr_hud_send(gs, gs, int(math.degrees(c.yaw_rad)) % 360, thr, alt, -vd)

    def _send_ekf_status(self, now: float) -> None:
        flags = (
            EKF_GOOD_FLAGS
            if self.gps_ok
            else mav.EKF_ATTITUDE | mav.EKF_VELOCITY_VERT | mav.EKF_CONST_POS_MODE
        )
        var = 0.02 if self.gps_ok else 1.2
        self.mav.ekf_status_report_send(flags, var, var, var, 0.02, 0.0, 0.0)

    def _send_home_position(self, now: float) -> None:
        if not self._now - self.t0_mono >= self.cfg.gps_warmup_s:
            return
        lat, lon, alt = self.home_lla
        self.mav.home_position_send(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0.0, 0.0, 0.0,
            (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self.time_us(now),
        )  # fmt: skip

    def _send_system_time(self, now: float) -> None:
        self.mav.system_time_send(int(self.unix(now) * 1e6), self.boot_ms(now))

    def _send_autopilot_version(self, now: float) -> None:
        self.mav.autopilot_version_send(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [ord(ch) for ch in "1f2e3d4c"], [0] * 8, [0] * 8,
            0x1209, 0x5740, 0x4C46530000000000 + self.sysid, [self.sysid] + [0] * 17,
        )  # fmt: skip

    # == logs =========================================================================================
    def log_due(self, now: float) -> None:
        if now < self._next_log:
            return
        self._next_log += 1.0 / self.cfg.log_rate_hz
        if self._next_log < now:
            self._next_log = now + 1.0 / self.cfg.log_rate_hz
        self._write_logs(now)
        if now >= self._next_flush:
            self._next_flush = now + 1.0
            self.flush()

    def _write_logs(self, now: float) -> None:
        c = self.copter
        vn, ve, vd = c.velocity_ned
        tus = self.time_us(now)
        unix = self.unix(now)
        if self.df is not None:
            df = self.df
            h = self.home
            roll, pitch = math.degrees(c.roll_rad), math.degrees(c.pitch_rad)
            yaw = math.degrees(c.yaw_rad) % 360.0
            en, ee, ed = self._est_position()
            # Core 0 is the primary (matches the truth); core 1 is a second, noisier EKF core.
            df.write_row(
                "XKF1", tus, 0, roll, pitch, yaw, vn, ve, vd, vd, en - h[0], ee - h[1], ed - h[2], 0, 0, 0, 0
            )
            g = self.rng.gauss
            df.write_row(
                "XKF1", tus, 1, roll, pitch, yaw, vn + g(0, 0.05), ve + g(0, 0.05), vd + g(0, 0.05), vd,
                en - h[0] + g(0, 0.2), ee - h[1] + g(0, 0.2), ed - h[2] + g(0, 0.3), 0, 0, 0, 0,
            )  # fmt: skip
            lat, lon, alt = pymap3d.ned2geodetic(en, ee, ed, *self.origin)
            df.write_row("POS", tus, lat, lon, alt, h[2] - ed, h[2] - ed)
            b = self.battery
            df.write_row(
                "BAT",
                tus,
                0,
                b.voltage_v,
                b.voltage_v + 0.01 * b.current_a,
                b.current_a,
                b.used_mah,
                b.energy_wh,
                25.0,
                0.01,
                round(b.remaining_frac * 100),
            )
            df.write_row("ATT", tus, roll, roll, pitch, pitch, yaw, yaw, 0.0, 0.0, 0)
            week, gms = unix_to_gps(unix)
            if self.gps_ok:
                gn, ge, gd = self._gps_reading()
                glat, glon, galt = pymap3d.ned2geodetic(gn, ge, gd, *self.origin)
                speed = math.hypot(vn, ve)
                crs = math.degrees(math.atan2(ve, vn)) % 360.0 if speed > 0.2 else 0.0
                df.write_row("GPS", tus, 0, 3, gms, week, 12, 0.8, glat, glon, galt, speed, crs, vd, 0.0, 1)
            else:
                df.write_row("GPS", tus, 0, 1, gms, week, 0, 99.99, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        if self.truth_f is not None:
            row = {
                "type": "state",
                "time_unix_s": round(unix, 6),
                "time_us": tus,
                "north_m": round(c.n - self.home[0], 4),
                "east_m": round(c.e - self.home[1], 4),
                "down_m": round(c.d - self.home[2], 4),
                "sim_north_m": round(c.n, 4),
                "sim_east_m": round(c.e, 4),
                "sim_down_m": round(c.d, 4),
                "vn_m_s": round(vn, 4),
                "ve_m_s": round(ve, 4),
                "vd_m_s": round(vd, 4),
                "mode": MODE_NAMES.get(self.mode, str(self.mode)),
                "armed": self.armed,
                "landed": self.landed,
                "target_north_m": None if self.target is None else round(self.target[0] - self.home[0], 4),
                "target_east_m": None if self.target is None else round(self.target[1] - self.home[1], 4),
                "target_down_m": None if self.target is None else round(self.target[2] - self.home[2], 4),
                "battery_frac": round(self.battery.remaining_frac, 5),
            }
            self.truth_f.write(json.dumps(row) + "\n")

    def _truth_cmd(self, what: str, recv_unix: float, target: tuple[float, float, float] | None) -> None:
        if self.truth_f is None:
            return
        applied = self.unix(self._now)
        h = self.home
        row = {
            "type": "command",
            "what": what,
            "received_unix_s": round(recv_unix, 6),
            "applied_unix_s": round(applied, 6),
            "applied_delay_s": round(applied - recv_unix, 6),
            "target_north_m": None if target is None else round(target[0] - h[0], 4),
            "target_east_m": None if target is None else round(target[1] - h[1], 4),
            "target_down_m": None if target is None else round(target[2] - h[2], 4),
        }
        self.truth_f.write(json.dumps(row) + "\n")

    def flush(self) -> None:
        if self.df is not None:
            self.df.flush()
        if self.truth_f is not None:
            self.truth_f.flush()

    def close(self) -> None:
        self.link.close()
        if self.df is not None:
            self.df.close()
            self.df = None
        if self.truth_f is not None:
            self.truth_f.close()
            self.truth_f = None

    # == snapshot =====================================================================================
    def truth(self, now: float) -> VehicleTruth:
        c = self.copter
        lat, lon, alt = pymap3d.ned2geodetic(c.n, c.e, c.d, *self.origin)
        vn, ve, vd = c.velocity_ned
        h = self.home
        return VehicleTruth(
            sysid=self.sysid, time_s=now - self.t0_mono, north_m=c.n, east_m=c.e, down_m=c.d,
            lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt), height_m=h[2] - c.d,
            vn_m_s=vn, ve_m_s=ve, vd_m_s=vd, yaw_deg=math.degrees(c.yaw_rad) % 360.0, mode=self.mode,
            mode_name=MODE_NAMES.get(self.mode, str(self.mode)), armed=self.armed, landed=self.landed,
            landed_state=self.landed_state(), battery_frac=self.battery.remaining_frac,
            battery_v=self.battery.voltage_v, home_north_m=h[0], home_east_m=h[1], home_down_m=h[2],
            home_lat_deg=self.home_lla[0], home_lon_deg=self.home_lla[1], home_alt_m=self.home_lla[2],
            gps_ok=self.gps_ok, collisions=self.collisions, commands=self.commands,
            target_ned_m=self.target,
        )  # fmt: skip


def _reset_parser(parser: Any) -> None:
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mav.HEADER_LEN_V1 + 2


def _pid(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


_MSG_NAMES: dict[int, str] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT",
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    mav.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    mav.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: "BATTERY_STATUS",
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: "GPS_RAW_INT",
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
    mav.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: "POSITION_TARGET_GLOBAL_INT",
    mav.MAVLINK_MSG_ID_VFR_HUD: "VFR_HUD",
    mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT: "EKF_STATUS_REPORT",
    mav.MAVLINK_MSG_ID_HOME_POSITION: "HOME_POSITION",
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: "SYSTEM_TIME",
    mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "AUTOPILOT_VERSION",
}

_HANDLERS: dict[str, Callable[[SimVehicle, float, Any], None]] = {
    "COMMAND_LONG": SimVehicle._on_command_long,
    "COMMAND_INT": SimVehicle._on_command_int,
    "SET_MODE": SimVehicle._on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": SimVehicle._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": SimVehicle._on_set_position_target_global_int,
    "PARAM_REQUEST_LIST": SimVehicle._on_param_request_list,
    "PARAM_REQUEST_READ": SimVehicle._on_param_request_read,
    "PARAM_SET": SimVehicle._on_param_set,
    "MISSION_REQUEST_LIST": SimVehicle._on_mission_request_list,
    "MISSION_REQUEST_INT": SimVehicle._on_mission_request_int,
    "MISSION_REQUEST": SimVehicle._on_mission_request_int,
    "MISSION_COUNT": SimVehicle._on_mission_count,
    "MISSION_ITEM_INT": SimVehicle._on_mission_item,
    "MISSION_ITEM": SimVehicle._on_mission_item,
    "MISSION_CLEAR_ALL": SimVehicle._on_mission_clear_all,
    "MISSION_SET_CURRENT": SimVehicle._on_mission_set_current,
    "REQUEST_DATA_STREAM": SimVehicle._on_request_data_stream,
    "TIMESYNC": SimVehicle._on_timesync,
}

_COMMANDS: dict[int, Callable[[SimVehicle, float, Cmd], int]] = {
    mav.MAV_CMD_COMPONENT_ARM_DISARM: SimVehicle._cmd_arm,
    mav.MAV_CMD_DO_SET_MODE: SimVehicle._cmd_set_mode,
    mav.MAV_CMD_NAV_TAKEOFF: SimVehicle._cmd_takeoff,
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: SimVehicle._cmd_rtl,
    mav.MAV_CMD_NAV_LAND: SimVehicle._cmd_land,
    mav.MAV_CMD_NAV_LOITER_UNLIM: SimVehicle._cmd_loiter_unlim,
    mav.MAV_CMD_DO_REPOSITION: SimVehicle._cmd_reposition,
    mav.MAV_CMD_DO_CHANGE_SPEED: SimVehicle._cmd_change_speed,
    mav.MAV_CMD_CONDITION_YAW: SimVehicle._cmd_condition_yaw,
    mav.MAV_CMD_SET_MESSAGE_INTERVAL: SimVehicle._cmd_set_message_interval,
    mav.MAV_CMD_GET_MESSAGE_INTERVAL: SimVehicle._cmd_get_message_interval,
    mav.MAV_CMD_REQUEST_MESSAGE: SimVehicle._cmd_request_message,
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: SimVehicle._cmd_autopilot_caps,
    mav.MAV_CMD_GET_HOME_POSITION: SimVehicle._cmd_get_home,
    mav.MAV_CMD_DO_SET_HOME: SimVehicle._cmd_set_home,
    mav.MAV_CMD_MISSION_START: SimVehicle._cmd_mission_start,
}
