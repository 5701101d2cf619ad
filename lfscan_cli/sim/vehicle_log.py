"""The logs of one simulated vehicle: a DataFlash .BIN like ArduCopter's and a ground-truth .jsonl.

Every method is a no-op when the simulator runs without logs, so the other rooms call them freely.
DataFlash positions are the EKF estimate relative to home (XKF1) or geodetic (POS, GPS); the truth file
holds the true state (relative to home and in the simulator frame) and, per motion command, when it
was received and when it took effect.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from lfscan_cli.ardupilot import (
    LogErrorCode,
    LogErrorSubsystem,
    LogEvent,
    ModeReason,
    copter_mode_name,
    unix_to_gps,
)
from lfscan_cli.sim.clock import SimClock
from lfscan_cli.sim.dataflash import DataFlashWriter, open_sim_log
from lfscan_cli.sim.physics import Ned

if TYPE_CHECKING:  # pragma: no cover
    from lfscan_cli.sim.autopilot import Autopilot


# Noise of the second EKF core's XKF1 rows (core 0, the primary, is the estimate itself).
_CORE1_VEL_NOISE_M_S = 0.05
_CORE1_POS_NOISE_M = (0.2, 0.2, 0.3)
_FLUSH_EVERY_S = 1.0


class VehicleLog:
    """DataFlash and truth records of one vehicle."""

    def __init__(self, stem: Path | None, sysid: int, clock: SimClock, log_rate_hz: float) -> None:
        self.clock = clock
        self.interval_s = 1.0 / log_rate_hz
        self.df: DataFlashWriter | None = None
        self.truth_f: TextIO | None = None
        self.paths: tuple[Path, Path] | None = None
        if stem is not None:
            bin_path = stem.with_suffix(".BIN")
            truth_path = stem.with_suffix(".truth.jsonl")
            self.df = open_sim_log(bin_path, sysid)
            self.truth_f = open(truth_path, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()
            self.paths = (bin_path, truth_path)
        self._next_row = clock.t0_mono
        self._next_flush = clock.t0_mono + _FLUSH_EVERY_S

    # -- events ---------------------------------------------------------------------------------------
    def parameter(self, now: float | None, name: str, value: float) -> None:
        """PARM (at time 0 for the start-up values: now None)."""
        if self.df is not None:
            self.df.write_row("PARM", 0 if now is None else self.clock.time_us(now), name, value, value)

    def mode(self, now: float | None, mode: int, reason: ModeReason) -> None:
        """MODE: mode number twice (name and number columns) and why it changed."""
        if self.df is not None:
            self.df.write_row("MODE", 0 if now is None else self.clock.time_us(now), mode, mode, int(reason))

    def message(self, now: float, text: str) -> None:
        """MSG: what the vehicle said (its STATUSTEXT)."""
        if self.df is not None:
            self.df.write_row("MSG", self.clock.time_us(now), text[:64])

    def event(self, now: float, event: LogEvent) -> None:
        if self.df is not None:
            self.df.write_row("EV", self.clock.time_us(now), int(event))

    def error(self, now: float, subsystem: LogErrorSubsystem, code: LogErrorCode) -> None:
        if self.df is not None:
            self.df.write_row("ERR", self.clock.time_us(now), int(subsystem), int(code))

    def guided_target(self, now: float, pos_from_home_m: Ned | None, vel_m_s: Ned | None) -> None:
        """GUIP when a GUIDED target is received: Type 0 position, 1 velocity, 2 both; NED m from home."""
        if self.df is None:
            return
        p = pos_from_home_m if pos_from_home_m is not None else (math.nan,) * 3
        v = vel_m_s or (0.0, 0.0, 0.0)
        kind = (
            2
            if pos_from_home_m is not None and vel_m_s is not None
            else (0 if pos_from_home_m is not None else 1)
        )
        self.df.write_row("GUIP", self.clock.time_us(now), kind, *p, 0, *v, 0.0, 0.0, 0.0)

    def command(self, now: float, c: Any, result: int) -> None:
        """MAVC: one COMMAND_LONG/INT (a protocol.Cmd) and its MAV_RESULT."""
        if self.df is None:
            return
        xi = int(round(c.x * 1e7)) if c.is_int else 0
        yi = int(round(c.y * 1e7)) if c.is_int else 0
        self.df.write_row(
            "MAVC", self.clock.time_us(now), c.target[0], c.target[1], c.src[0], c.src[1], c.frame,
            c.command, c.p1, c.p2, c.p3, c.p4, xi, yi, c.z, result, 0 if c.is_int else 1,
        )  # fmt: skip

    def command_applied(self, what: str, received_unix_s: float, target: Ned | None, home: Ned) -> None:
        """Truth row of a motion command that took effect now (target in the simulator frame)."""
        if self.truth_f is None:
            return
        applied = self.clock.unix_s(self.clock.now)
        row = {
            "type": "command",
            "what": what,
            "received_unix_s": round(received_unix_s, 6),
            "applied_unix_s": round(applied, 6),
            "applied_delay_s": round(applied - received_unix_s, 6),
            "target_north_m": None if target is None else round(target[0] - home[0], 4),
            "target_east_m": None if target is None else round(target[1] - home[1], 4),
            "target_down_m": None if target is None else round(target[2] - home[2], 4),
        }
        self.truth_f.write(json.dumps(row) + "\n")

    # -- periodic rows --------------------------------------------------------------------------------
    def due(self, now: float, ap: Autopilot) -> None:
        """Write the state rows when their time has come (log_rate_hz); flush once a second."""
        if now < self._next_row:
            return
        self._next_row += self.interval_s
        if self._next_row < now:
            self._next_row = now + self.interval_s
        self._state_rows(now, ap)
        if now >= self._next_flush:
            self._next_flush = now + _FLUSH_EVERY_S
            self.flush()

    def _state_rows(self, now: float, ap: Autopilot) -> None:
        c = ap.copter
        vn, ve, vd = c.velocity_ned
        tus = self.clock.time_us(now)
        unix = self.clock.unix_s(now)
        h = ap.home_ned_m
        if self.df is not None:
            df = self.df
            roll, pitch = math.degrees(c.roll_rad), math.degrees(c.pitch_rad)
            yaw = math.degrees(c.yaw_rad) % 360.0
            en, ee, ed = ap.est_position()
            # Core 0 is the primary (matches the truth); core 1 is a second, noisier EKF core.
            df.write_row(
                "XKF1", tus, 0, roll, pitch, yaw, vn, ve, vd, vd, en - h[0], ee - h[1], ed - h[2], 0, 0, 0, 0
            )
            g = ap.rng.gauss
            sv = _CORE1_VEL_NOISE_M_S
            sn, se, sd = _CORE1_POS_NOISE_M
            df.write_row(
                "XKF1", tus, 1, roll, pitch, yaw, vn + g(0, sv), ve + g(0, sv), vd + g(0, sv), vd,
                en - h[0] + g(0, sn), ee - h[1] + g(0, se), ed - h[2] + g(0, sd), 0, 0, 0, 0,
            )  # fmt: skip
            lat, lon, alt = ap.to_lla(en, ee, ed)
            df.write_row("POS", tus, lat, lon, alt, h[2] - ed, h[2] - ed)
            b = ap.battery
            df.write_row(
                "BAT", tus, 0, b.voltage_v, b.voltage_v + 0.01 * b.current_a, b.current_a, b.used_mah,
                b.energy_wh, 25.0, 0.01, round(b.remaining_frac * 100),
            )  # fmt: skip
            df.write_row("ATT", tus, roll, roll, pitch, pitch, yaw, yaw, 0.0, 0.0, 0)
            week, gms = unix_to_gps(unix)
            if ap.gps_ok:
                gn, ge, gd = ap.gps_reading()
                glat, glon, galt = ap.to_lla(gn, ge, gd)
                speed = math.hypot(vn, ve)
                crs = math.degrees(math.atan2(ve, vn)) % 360.0 if speed > 0.2 else 0.0
                df.write_row("GPS", tus, 0, 3, gms, week, 12, 0.8, glat, glon, galt, speed, crs, vd, 0.0, 1)
            else:
                df.write_row("GPS", tus, 0, 1, gms, week, 0, 99.99, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
        if self.truth_f is not None:
            t = ap.target_ned_m
            row = {
                "type": "state",
                "time_unix_s": round(unix, 6),
                "time_us": tus,
                "north_m": round(c.north_m - h[0], 4),
                "east_m": round(c.east_m - h[1], 4),
                "down_m": round(c.down_m - h[2], 4),
                "sim_north_m": round(c.north_m, 4),
                "sim_east_m": round(c.east_m, 4),
                "sim_down_m": round(c.down_m, 4),
                "vn_m_s": round(vn, 4),
                "ve_m_s": round(ve, 4),
                "vd_m_s": round(vd, 4),
                "mode": copter_mode_name(ap.mode),
                "armed": ap.armed,
                "landed": ap.landed,
                "target_north_m": None if t is None else round(t[0] - h[0], 4),
                "target_east_m": None if t is None else round(t[1] - h[1], 4),
                "target_down_m": None if t is None else round(t[2] - h[2], 4),
                "battery_frac": round(ap.battery.remaining_frac, 5),
            }
            self.truth_f.write(json.dumps(row) + "\n")

    # -- files ----------------------------------------------------------------------------------------
    def flush(self) -> None:
        if self.df is not None:
            self.df.flush()
        if self.truth_f is not None:
            self.truth_f.flush()

    def close(self) -> None:
        if self.df is not None:
            self.df.close()
            self.df = None
        if self.truth_f is not None:
            self.truth_f.close()
            self.truth_f = None
