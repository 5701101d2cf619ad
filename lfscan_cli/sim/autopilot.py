"""The autopilot of one simulated copter: modes, arming, guidance, RTL, touchdown, collisions, battery,
fence and failsafes, as ArduCopter does them. It knows nothing of MAVLink: the protocol room calls its
methods (they return MAV_RESULT values), the telemetry room reads its state.

Frames: the simulator frame (NED metres from the reference home) for every position here;
`home_ned_m` is the vehicle's own home in that frame.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Callable

import pymap3d
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.ardupilot import (
    ARM_DISARM_FORCE_MAGIC,
    FS_GCS_TIMEOUT_DEFAULT_S,
    CopterMode,
    GcsFailsafe,
    LogErrorCode,
    LogErrorSubsystem,
    LogEvent,
    ModeReason,
    Severity,
)
from lfscan_cli.sim.clock import SimClock
from lfscan_cli.sim.config import FaultConfig, SimConfig
from lfscan_cli.sim.geo import NedToLla, exact_lla
from lfscan_cli.sim.physics import G_M_S2, Battery, Copter, Limits, Ned, Terrain
from lfscan_cli.sim.vehicle_log import VehicleLog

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
SUPPORTED_MODES = frozenset({STABILIZE, ALT_HOLD, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE})
"""The modes this simulator flies; others are refused as ArduCopter refuses a mode it cannot enter."""
ARMABLE_MODES = frozenset({STABILIZE, ALT_HOLD, GUIDED, LOITER, POSHOLD})
HOLD_MODES = frozenset({STABILIZE, ALT_HOLD, LOITER, POSHOLD, BRAKE})
"""Modes that hold position in the air without pilot input (the simulator has no RC)."""

ACCEPTED = mav.MAV_RESULT_ACCEPTED
DENIED = mav.MAV_RESULT_DENIED
UNSUPPORTED = mav.MAV_RESULT_UNSUPPORTED
FAILED = mav.MAV_RESULT_FAILED

VEL_TIMEOUT_S = 3.0
"""GUIDED velocity targets expire after this; ArduCopter then holds position."""
TAKEOFF_DONE_M = 0.1
"""A takeoff becomes a position hold within this of its altitude."""
LIFTOFF_MARGIN_M = 0.2
"""A target this far above the ground under the vehicle lifts it off."""
RTL_CLIMB_DONE_M = 0.2
RTL_OVER_HOME_M = 0.3
RTL_STOPPED_M_S = 0.2
GUST_FREE_HEIGHT_M = 1.0
"""No gusts below this height: they would bounce a copter lifting off or touching down."""
COLLISION_REPORT_EVERY = 25
"""After the first, one collision STATUSTEXT per this many collisions (not one per physics step)."""
EKF_ERROR_TAU_S = 5.0
"""Correlation time of the EKF position error (a slow random walk)."""
FREE_FALL_MAX_M_S = 30.0
GROUND_CLEARANCE_M = 0.05
"""Arming checks the point this far above the feet for an obstacle."""


class Autopilot:
    """Flight state and ArduCopter's rules for one vehicle; everything runs on the simulator thread.

    `say(severity, text)` sends a STATUSTEXT; `announce(name)` sends one telemetry message at once
    (HEARTBEAT after a mode or arming change, EXTENDED_SYS_STATE at touchdown and liftoff).
    """

    def __init__(
        self,
        sysid: int,
        config: SimConfig,
        origin_lla: tuple[float, float, float],
        terrain: Terrain,
        clock: SimClock,
        log: VehicleLog,
        say: Callable[[int, str], None],
        announce: Callable[[str], None],
    ) -> None:
        self.sysid = sysid
        self.cfg = config
        self.origin_lla = origin_lla
        self.terrain = terrain
        self.clock = clock
        self.log = log
        self.say = say
        self.announce = announce
        self.fault = FaultConfig(**vars(config.fault_of(sysid)))
        self.rng = random.Random(config.seed * 7919 + sysid)
        off_n, off_e = config.offset_of(sysid)
        ground_d = terrain.ground_down_m(off_n, off_e)
        self.home_ned_m: Ned = (off_n, off_e, ground_d)
        self.home_lla = exact_lla(self.home_ned_m, origin_lla)
        self.to_lla = NedToLla(origin_lla)
        """The vehicle's own positions (truth, estimate, GPS) to WGS84."""
        self.copter = Copter(
            off_n, off_e, ground_d, config.seed * 31 + sysid, config.wind_gust_m_s, config.wind_tau_s
        )
        self.battery = Battery(config.battery_capacity_mah, config.battery_cells, config.hover_current_a)
        # Mode and guidance.
        self.mode: int = STABILIZE
        self.armed = False
        self.landed = True
        self.guidance = "idle"  # idle | pos | vel | takeoff
        self.target_ned_m: Ned | None = None
        self.target_vel_m_s: Ned | None = None
        self.vel_deadline = 0.0
        self.yaw_target_rad: float | None = None
        self.speed_override_m_s: float | None = None
        self.hold_ned_m: Ned | None = None
        self.rtl_phase = ""  # climb | return | loiter | descend
        self.rtl_alt_down_m = 0.0
        self.phase_since = 0.0
        self.touchdown_at: float | None = None
        self.armed_ground_since: float | None = None
        # Counters and failures.
        self.collisions = 0
        self.commands = 0
        """Commands (COMMAND_LONG/INT, SET_MODE, position targets) received so far."""
        self.gps_lost = False
        self.gps_lost_until: float | None = None
        self.failsafe = ""  # "ekf" while the EKF failsafe holds
        self.fence_breached = False
        self.batt_fs = 0  # 0 none, 1 low, 2 critical
        self.battery_failed = False
        self.gcs_failsafe = False
        self.gcs_last_seen: float | None = None
        self._ekf_err = [0.0, 0.0, 0.0]
        self._lla_cache: tuple[float, tuple[float, float, float]] | None = None

    # == parameters ======================================================================================
    def apply_params(self, p: dict[str, float]) -> None:
        """Take the ArduCopter parameters (their units: cm, cm/s, ms, mAh) into the controller limits."""
        self.lim = Limits(
            speed_m_s=max(p["WPNAV_SPEED"], 20.0) / 100.0,
            speed_up_m_s=max(p["WPNAV_SPEED_UP"], 10.0) / 100.0,
            speed_down_m_s=max(p["WPNAV_SPEED_DN"], 10.0) / 100.0,
            accel_m_s2=max(p["WPNAV_ACCEL"], 50.0) / 100.0,
            accel_z_m_s2=max(p["WPNAV_ACCEL_Z"], 50.0) / 100.0,
            kp_xy=max(p["PSC_POSXY_P"], 0.1),
            kp_z=max(p["PSC_POSZ_P"], 0.1),
        )
        self.land_speed_m_s = max(p["LAND_SPEED"], 30.0) / 100.0
        self.land_speed_high_m_s = (
            p["LAND_SPEED_HIGH"] / 100.0 if p["LAND_SPEED_HIGH"] > 0 else self.lim.speed_down_m_s
        )
        self.land_alt_low_m = p["LAND_ALT_LOW"] / 100.0
        self.rtl_alt_m = p["RTL_ALT"] / 100.0
        self.rtl_loiter_s = p["RTL_LOIT_TIME"] / 1000.0
        self.rtl_speed_m_s = p["RTL_SPEED"] / 100.0 if p["RTL_SPEED"] > 0 else None
        self.disarm_delay_s = p["DISARM_DELAY"]
        self.takeoff_alt_m = max(p["PILOT_TKOFF_ALT"] / 100.0, 1.0)
        if p["BATT_CAPACITY"] > 0:
            self.battery.capacity_mah = p["BATT_CAPACITY"]
        self.batt_low_mah = p["BATT_LOW_MAH"]
        self.batt_crt_mah = p["BATT_CRT_MAH"]
        self.fence_enabled = p["FENCE_ENABLE"] > 0
        self.fence_type = int(p["FENCE_TYPE"])
        self.fence_alt_max_m = p["FENCE_ALT_MAX"]
        self.fence_radius_m = p["FENCE_RADIUS"]
        self.fs_gcs = int(p.get("FS_GCS_ENABLE", 0))
        self.fs_gcs_timeout_s = p.get("FS_GCS_TIMEOUT", FS_GCS_TIMEOUT_DEFAULT_S)
        self.gcs_sysid = int(p.get("SYSID_MYGCS", 255))

    # == where the vehicle is ============================================================================
    @property
    def gps_ok(self) -> bool:
        return not self.gps_lost and self.ekf_ready(self.clock.now)

    def ekf_ready(self, now: float) -> bool:
        """GPS warm-up over: the EKF has an origin (global positions exist from then on)."""
        return now - self.clock.t0_mono >= self.cfg.gps_warmup_s

    def lla(self) -> tuple[float, float, float]:
        """True position as (lat, lon, alt AMSL), cached per physics step."""
        c = self._lla_cache
        now = self.clock.now
        if c is not None and c[0] == now:
            return c[1]
        val = self.to_lla(*self.copter.position_ned_m)
        self._lla_cache = (now, val)
        return val

    def ned_from_lla(self, lat: float, lon: float, alt_amsl: float) -> Ned:
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt_amsl, *self.origin_lla)
        return float(n), float(e), float(d)

    def global_to_ned(self, lat: float, lon: float, z: float, frame: int) -> Ned | None:
        """A global target to the simulator frame; altitude by frame (AMSL, relative to home, terrain)."""
        if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            alt = z
        elif frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = self.home_lla[2] + z
        elif frame in (mav.MAV_FRAME_GLOBAL_TERRAIN_ALT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            n, e, _ = self.ned_from_lla(lat, lon, self.home_lla[2])
            ground_alt = self.origin_lla[2] - self.terrain.ground_down_m(n, e)
            alt = ground_alt + z
        else:
            return None
        return self.ned_from_lla(lat, lon, alt)

    def height_m(self) -> float:
        """Height above home, m."""
        return self.home_ned_m[2] - self.copter.down_m

    def est_position(self) -> Ned:
        """EKF position estimate (simulator frame): truth plus a small slowly varying error."""
        c = self.copter
        e = self._ekf_err
        return c.north_m + e[0], c.east_m + e[1], c.down_m + e[2]

    def gps_reading(self) -> Ned:
        """One noisy GPS position (simulator frame)."""
        s = self.cfg.gps_noise_m
        c = self.copter
        g = self.rng.gauss
        return c.north_m + g(0, s), c.east_m + g(0, s), c.down_m + g(0, 1.5 * s)

    def landed_state(self) -> int:
        """MAV_LANDED_STATE as in EXTENDED_SYS_STATE."""
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.guidance == "takeoff" and self.mode == GUIDED:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode == LAND or (self.mode == RTL and self.rtl_phase == "descend"):
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def set_home(self, ned: Ned | None) -> None:
        """New home at a point (None: where the vehicle is)."""
        self.home_ned_m = self.copter.position_ned_m if ned is None else ned
        self.home_lla = exact_lla(self.home_ned_m, self.origin_lla)

    # == arming ==========================================================================================
    def arm_command(self, now: float, arm: bool, magic: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; param2 = 21196 forces (skips the checks)."""
        force = abs(magic - ARM_DISARM_FORCE_MAGIC) < 0.5
        if arm:
            if self.armed:
                return ACCEPTED
            reason = None if force else self.prearm_failure()
            if reason is not None:
                self.say(Severity.CRITICAL, reason)
                return FAILED
            self.arm(now)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            self.say(Severity.CRITICAL, "Disarm: not landed")
            return FAILED
        self.disarm(now, "GCS")
        return ACCEPTED

    def prearm_failure(self) -> str | None:
        """Why arming is refused, or None."""
        if not self.ekf_ready(self.clock.now):
            return "PreArm: EKF3 waiting for GPS config data"
        if self.gps_lost:
            return "PreArm: GPS 1: Bad fix"
        if self.gcs_failsafe:
            return "PreArm: GCS failsafe on"  # as the real SITL says while its GCS is silent
        if self.mode not in ARMABLE_MODES:
            return "Arm: Mode not armable"
        if self.battery.remaining_frac * self.battery.capacity_mah <= self.batt_low_mah or self.batt_fs:
            return "PreArm: Battery 1 below minimum arming capacity"
        c = self.copter
        if self.terrain.occupied(c.north_m, c.east_m, c.down_m - GROUND_CLEARANCE_M):
            return "PreArm: vehicle inside an obstacle"
        return None

    def arm(self, now: float) -> None:
        self.armed = True
        self.armed_ground_since = now
        self.touchdown_at = None
        self.guidance = "idle"
        self.target_ned_m = None
        self.say(Severity.INFO, "Arming motors")
        self.log.event(now, LogEvent.ARMED)
        self.announce("HEARTBEAT")  # clients see the new state without waiting for the 1 Hz beat

    def disarm(self, now: float, why: str) -> None:
        self.armed = False
        self.guidance = "idle"
        self.target_ned_m = None
        self.target_vel_m_s = None
        self.armed_ground_since = None
        self.touchdown_at = None
        self.say(Severity.INFO, f"Disarming motors ({why})")
        self.log.event(now, LogEvent.DISARMED)
        self.announce("HEARTBEAT")

    # == modes ===========================================================================================
    def set_mode(self, now: float, mode: int, reason: ModeReason = ModeReason.GCS_COMMAND) -> int:
        """Change flight mode as ArduCopter does; returns a MAV_RESULT."""
        if mode not in SUPPORTED_MODES:
            self.say(Severity.WARNING, f"Flight mode change failed ({mode})")
            return FAILED
        if mode == self.mode:
            return ACCEPTED
        c = self.copter
        if mode in HOLD_MODES:
            # Hold at the stopping point (where the vehicle can stop with its acceleration limit).
            a = self.lim.accel_m_s2
            stop_n = c.north_m + c.vn_m_s * abs(c.vn_m_s) / (2 * a)
            stop_e = c.east_m + c.ve_m_s * abs(c.ve_m_s) / (2 * a)
            self.hold_ned_m = (stop_n, stop_e, c.down_m)
        elif mode == RTL:
            self._rtl_start(now)
        elif mode == LAND:
            self.hold_ned_m = c.position_ned_m
        elif mode == GUIDED:
            self.guidance = "idle"
            self.target_ned_m = c.position_ned_m
            self.target_vel_m_s = None
        self.mode = mode
        if mode != GUIDED:
            self.guidance = "idle"
        self.log.mode(now, mode, reason)
        self.announce("HEARTBEAT")
        return ACCEPTED

    def _rtl_start(self, now: float) -> None:
        # Climb to max(RTL_ALT, current height) first (down is negative up).
        self.rtl_alt_down_m = min(self.home_ned_m[2] - self.rtl_alt_m, self.copter.down_m)
        self.rtl_phase = "climb"
        self.phase_since = now

    # == guidance ========================================================================================
    def takeoff_check(self) -> int | None:
        """Why MAV_CMD_NAV_TAKEOFF is refused now (a MAV_RESULT), or None."""
        if self.mode != GUIDED:
            self.say(Severity.WARNING, "Takeoff: mode is not GUIDED")
            return FAILED
        if not self.armed or not self.landed:
            return FAILED
        return None

    def takeoff_target(self, alt_m: float) -> Ned:
        """The point `alt_m` above the ground under the vehicle (the takeoff default when not > 0)."""
        if not alt_m > 0:
            alt_m = self.takeoff_alt_m
        c = self.copter
        return c.north_m, c.east_m, self.terrain.ground_down_m(c.north_m, c.east_m) - alt_m

    def start_takeoff(self, target: Ned) -> None:
        if self.mode == GUIDED and self.armed:
            self.guidance = "takeoff"
            self.target_ned_m = target
            self.target_vel_m_s = None
            self.armed_ground_since = None

    def set_target(
        self, pos: Ned | None, vel: Ned | None, yaw_rad: float | None, speed_m_s: float | None = None
    ) -> None:
        """A GUIDED position and/or velocity target (no effect outside GUIDED or disarmed)."""
        if self.mode != GUIDED or not self.armed:
            return
        if pos is None and vel is None:
            if yaw_rad is not None:
                self.yaw_target_rad = yaw_rad
            return
        if pos is not None:
            self.guidance = "pos"
            self.target_ned_m = pos
            self.target_vel_m_s = vel
        else:
            self.guidance = "vel"
            self.target_ned_m = None
            self.target_vel_m_s = vel
            self.vel_deadline = self.clock.now + VEL_TIMEOUT_S
        if yaw_rad is not None:
            self.yaw_target_rad = yaw_rad % (2 * math.pi)
        if speed_m_s is not None:
            self.speed_override_m_s = speed_m_s

    def set_speed(self, speed_m_s: float) -> None:
        if speed_m_s > 0:
            self.speed_override_m_s = speed_m_s

    def set_yaw(self, yaw_deg: float, relative: bool, clockwise: bool) -> None:
        yaw = math.radians(yaw_deg)
        if relative:
            yaw = self.copter.yaw_rad + (1.0 if clockwise else -1.0) * yaw
        self.yaw_target_rad = yaw % (2 * math.pi)

    # == the GCS failsafe ================================================================================
    def gcs_heartbeat(self, now: float, sysid: int) -> None:
        """A HEARTBEAT from system `sysid`: the GCS failsafe counts only SYSID_MYGCS's (as ArduPilot)."""
        if sysid == self.gcs_sysid:
            self.gcs_last_seen = now

    def _gcs_failsafe_check(self, now: float) -> None:
        # As ArduCopter's failsafe_gcs_check: never before the GCS was first heard, RTL (or what
        # FS_GCS_ENABLE says) once its heartbeats stop for FS_GCS_TIMEOUT, cleared when they return.
        if self.fs_gcs == GcsFailsafe.DISABLED or self.gcs_last_seen is None:
            return
        silent = now - self.gcs_last_seen > self.fs_gcs_timeout_s
        if not silent and self.gcs_failsafe:
            self.gcs_failsafe = False
            self.say(Severity.WARNING, "GCS Failsafe Cleared")
            self.log.error(now, LogErrorSubsystem.FAILSAFE_GCS, LogErrorCode.RESOLVED)
        elif silent and not self.gcs_failsafe:
            self.gcs_failsafe = True
            self._gcs_failsafe_on(now)

    def _gcs_failsafe_on(self, now: float) -> None:
        self.log.error(now, LogErrorSubsystem.FAILSAFE_GCS, LogErrorCode.OCCURRED)
        if not self.armed:
            self.say(Severity.WARNING, "GCS Failsafe")
            return
        if self.landed:
            self.disarm(now, "GCS failsafe")
            self.say(Severity.WARNING, "GCS Failsafe - Disarming")
            return
        if self.mode == LAND and self.batt_fs >= 2:
            self.say(Severity.WARNING, "GCS + Battery Failsafe - Continuing Landing")
            return
        self.say(Severity.WARNING, "GCS Failsafe")
        action = self.fs_gcs
        if action == GcsFailsafe.LAND:
            self.set_mode(now, LAND, ModeReason.GCS_FAILSAFE)
        elif action == GcsFailsafe.BRAKE_OR_LAND:
            self.set_mode(now, BRAKE, ModeReason.GCS_FAILSAFE)
        else:
            # RTL, and the kinds the simulator has no mode for (SmartRTL retraces the path, the
            # DO_LAND_START mission): ArduCopter falls back to RTL for them, and so does this.
            self.set_mode(now, RTL, ModeReason.GCS_FAILSAFE)

    # == faults ==========================================================================================
    def fail_battery(self, capacity_frac: float) -> None:
        """Drop the remaining charge to capacity_frac of nominal."""
        self.battery_failed = True
        self.battery.fail(capacity_frac)
        self.say(Severity.CRITICAL, f"Battery 1 failure: {capacity_frac * 100:.0f}% left")

    def lose_gps(self, now: float, duration_s: float | None) -> None:
        """Lose GPS fix for duration_s (None = for good); in flight the EKF failsafe lands."""
        self.gps_lost = True
        self.gps_lost_until = math.inf if duration_s is None else now + duration_s
        self.say(Severity.CRITICAL, "GPS 1: lost fix")
        if self.armed and not self.landed and self.mode != LAND:
            self.failsafe = "ekf"
            self.say(Severity.CRITICAL, "EKF Failsafe: changed to LAND Mode")
            self.set_mode(now, LAND, ModeReason.EKF_FAILSAFE)
            self.log.error(now, LogErrorSubsystem.EKFCHECK, LogErrorCode.BAD_VARIANCE)

    def time_faults(self, now: float) -> None:
        """The configured battery failure and GPS loss when their time has come (and GPS back)."""
        f = self.fault
        t = now - self.clock.t0_mono
        if f.battery_failure_at_s is not None and not self.battery_failed and t >= f.battery_failure_at_s:
            self.fail_battery(f.capacity_after_frac)
        if (
            f.gps_loss_at_s is not None
            and t >= f.gps_loss_at_s
            and not self.gps_lost
            and self.gps_lost_until is None
        ):
            self.lose_gps(now, f.gps_loss_duration_s)
        if self.gps_lost and self.gps_lost_until is not None and now >= self.gps_lost_until:
            self.gps_lost = False
            self.say(Severity.INFO, "GPS 1: fix regained")
            if self.failsafe == "ekf":
                self.failsafe = ""

    # == stepping ========================================================================================
    def step(self, now: float, dt: float) -> None:
        """One physics step of dt seconds at monotonic time now (after `time_faults`)."""
        c = self.copter
        prev = c.position_ned_m
        flying = self.armed and not self.landed
        if self.armed and self.landed:
            self._on_ground_armed(now)
        elif not self.armed and not self.landed:
            # Motors off in the air: free fall (forced disarm).
            c.vd_m_s = min(c.vd_m_s + G_M_S2 * dt, FREE_FALL_MAX_M_S)
            c.down_m += c.vd_m_s * dt
        if self.armed and not self.landed:
            self._fly(now, dt)
        if not self.landed:
            self._contact(now, prev)
        self._battery(now, dt, flying)
        if flying:
            self._fence(now)
        self._gcs_failsafe_check(now)
        self._ekf_walk(dt)

    def _contact(self, now: float, prev: Ned) -> None:
        """Ground contact and collisions after a step from `prev`."""
        c = self.copter
        ground = self.terrain.ground_down_m(c.north_m, c.east_m)
        prev_ground = self.terrain.ground_down_m(prev[0], prev[1])
        if (
            c.down_m >= ground
            and prev[2] <= ground + 1e-6
            and (abs(ground - prev_ground) < 1e-6 or prev[2] <= ground)
        ):
            c.down_m = ground
            self._touchdown(now)
        elif self.terrain.occupied(c.north_m, c.east_m, c.down_m) or c.down_m > ground:
            self._collision(now, prev)

    def _ekf_walk(self, dt: float) -> None:
        # EKF error: a slow random walk, bounded by its standard deviation.
        s = self.cfg.position_noise_m
        if s > 0:
            a = math.exp(-dt / EKF_ERROR_TAU_S)
            b = s * math.sqrt(1 - a * a)
            g = self.rng.gauss
            e = self._ekf_err
            self._ekf_err = [a * e[0] + b * g(0, 1), a * e[1] + b * g(0, 1), a * e[2] + b * g(0, 1)]

    def _on_ground_armed(self, now: float) -> None:
        c = self.copter
        if self.mode == GUIDED and self.guidance in ("takeoff", "pos") and self.target_ned_m is not None:
            if self.target_ned_m[2] < self.terrain.ground_down_m(c.north_m, c.east_m) - LIFTOFF_MARGIN_M:
                self.landed = False
                self.touchdown_at = None
                self.armed_ground_since = None
                self.announce("EXTENDED_SYS_STATE")
                return
        if self.mode in (LAND, RTL):
            if self.touchdown_at is None:
                self.touchdown_at = now
            if now - self.touchdown_at >= self.cfg.land_disarm_s:
                self.disarm(now, "landed")
            return
        if self.armed_ground_since is None:
            self.armed_ground_since = now
        if self.disarm_delay_s > 0 and now - self.armed_ground_since >= self.disarm_delay_s:
            self.disarm(now, "auto disarm")

    def _fly(self, now: float, dt: float) -> None:
        c = self.copter
        lim = self.lim
        if self.speed_override_m_s is not None and self.mode == GUIDED:
            lim = dataclasses.replace(lim, speed_m_s=self.speed_override_m_s)
        pos = vel = None
        descend = None
        yaw = self.yaw_target_rad
        if self.mode == GUIDED:
            if self.guidance == "vel":
                if now > self.vel_deadline:
                    # ArduCopter stops when velocity commands stop coming.
                    self.guidance = "pos"
                    self.target_ned_m = c.position_ned_m
                    self.target_vel_m_s = None
                    pos = self.target_ned_m
                else:
                    vel = self.target_vel_m_s
            elif self.target_ned_m is not None:
                pos, vel = self.target_ned_m, self.target_vel_m_s
                if self.guidance == "takeoff" and abs(c.down_m - self.target_ned_m[2]) < TAKEOFF_DONE_M:
                    self.guidance = "pos"
            else:
                self.target_ned_m = c.position_ned_m
                pos = self.target_ned_m
        elif self.mode in HOLD_MODES:
            pos = self.hold_ned_m or c.position_ned_m
        elif self.mode == LAND:
            pos = self.hold_ned_m or c.position_ned_m
            descend = self._land_speed()
        elif self.mode == RTL:
            if self.rtl_speed_m_s is not None:
                lim = dataclasses.replace(lim, speed_m_s=self.rtl_speed_m_s)
            pos, descend = self._rtl(now)
            yaw = None
        gusty = self.terrain.ground_down_m(c.north_m, c.east_m) - c.down_m > GUST_FREE_HEIGHT_M
        c.step(dt, lim, pos=pos, vel=vel, descend_m_s=descend, yaw_target_rad=yaw, flying=gusty)

    def _land_speed(self) -> float:
        c = self.copter
        h = self.terrain.ground_down_m(c.north_m, c.east_m) - c.down_m
        return self.land_speed_high_m_s if h > self.land_alt_low_m else self.land_speed_m_s

    def _rtl(self, now: float) -> tuple[Ned, float | None]:
        """RTL's phases: climb, return, loiter over home, descend. Returns (target, descent speed)."""
        c = self.copter
        hn, he, _ = self.home_ned_m
        ph = self.rtl_phase
        if ph == "climb":
            if c.down_m <= self.rtl_alt_down_m + RTL_CLIMB_DONE_M:
                self.rtl_phase, self.phase_since = "return", now
            return (c.north_m, c.east_m, self.rtl_alt_down_m), None
        if ph == "return":
            over_home = math.hypot(c.north_m - hn, c.east_m - he) < RTL_OVER_HOME_M
            if over_home and math.hypot(c.vn_m_s, c.ve_m_s) < RTL_STOPPED_M_S:
                self.rtl_phase, self.phase_since = "loiter", now
            return (hn, he, self.rtl_alt_down_m), None
        if ph == "loiter":
            if now - self.phase_since >= self.rtl_loiter_s:
                self.rtl_phase, self.phase_since = "descend", now
            return (hn, he, self.rtl_alt_down_m), None
        return (hn, he, c.down_m), self._land_speed()

    def _touchdown(self, now: float) -> None:
        was_flying = not self.landed
        self.landed = True
        self.copter.stop_dead()
        self.guidance = "idle"
        self.target_ned_m = None
        self.target_vel_m_s = None
        if was_flying:
            self.touchdown_at = now
            self.armed_ground_since = now
            self.say(Severity.INFO, "Landed")
            self.log.event(now, LogEvent.LAND_COMPLETE)
            self.announce("EXTENDED_SYS_STATE")  # the landed state as soon as it changes

    def _collision(self, now: float, prev: Ned) -> None:
        c = self.copter
        c.place(*prev)
        c.stop_dead()
        self.collisions += 1
        cell = self.terrain.cell(*prev)
        self.hold_ned_m = prev
        if self.mode == GUIDED:
            self.guidance = "pos"
            self.target_ned_m = prev
            self.target_vel_m_s = None
        elif self.mode == RTL:
            # Like a pilot would: give up the return and hold where it is.
            self.set_mode(now, BRAKE, ModeReason.CRASH_FAILSAFE)
        if self.collisions == 1 or self.collisions % COLLISION_REPORT_EVERY == 0:
            where = f" near voxel {cell}" if cell is not None else ""
            self.say(Severity.CRITICAL, f"Crash: collision with obstacle{where}")
            self.log.error(now, LogErrorSubsystem.CRASH_CHECK, LogErrorCode.OCCURRED)

    def _battery(self, now: float, dt: float, flying: bool) -> None:
        c = self.copter
        acc = math.sqrt(c.an_m_s2 * c.an_m_s2 + c.ae_m_s2 * c.ae_m_s2 + c.ad_m_s2 * c.ad_m_s2)
        self.battery.step(dt, self.armed, flying, acc, -c.vd_m_s, math.hypot(c.vn_m_s, c.ve_m_s))
        if not flying:
            return
        left_mah = self.battery.remaining_frac * self.battery.capacity_mah
        if self.batt_fs < 2 and left_mah <= self.batt_crt_mah:
            self.batt_fs = 2
            self.say(Severity.CRITICAL, "Battery 1 is critical! Landing")
            if self.mode != LAND:
                self.set_mode(now, LAND, ModeReason.BATTERY_FAILSAFE)
            self.log.error(now, LogErrorSubsystem.FAILSAFE_BATT, LogErrorCode.OCCURRED)
        elif self.batt_fs < 1 and left_mah <= self.batt_low_mah:
            self.batt_fs = 1
            self.say(Severity.CRITICAL, "Battery 1 is low! Returning to launch")
            if self.mode not in (RTL, LAND):
                self.set_mode(now, RTL, ModeReason.BATTERY_FAILSAFE)
            self.log.error(now, LogErrorSubsystem.FAILSAFE_BATT, LogErrorCode.OCCURRED)

    def _fence(self, now: float) -> None:
        if not self.fence_enabled or self.fence_breached or self.mode in (RTL, LAND):
            return
        c = self.copter
        high = bool(self.fence_type & 1) and self.height_m() > self.fence_alt_max_m
        far = bool(self.fence_type & 2) and (
            math.hypot(c.north_m - self.home_ned_m[0], c.east_m - self.home_ned_m[1]) > self.fence_radius_m
        )
        if high or far:
            self.fence_breached = True
            self.say(Severity.CRITICAL, "Fence breach: returning to launch")
            self.set_mode(now, RTL, ModeReason.FENCE_BREACHED)
            self.log.error(now, LogErrorSubsystem.FAILSAFE_FENCE, LogErrorCode.OCCURRED)
