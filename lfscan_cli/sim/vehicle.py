"""One simulated ArduCopter: its link and the four rooms that make it up.

    protocol.py   what each MAVLink message or command does (the _on_*/_cmd_* tables)
    autopilot.py  modes, arming, guidance, RTL, touchdown, collisions, battery, fence, failsafes
    telemetry.py  the streams and how each message is built
    vehicle_log.py  the DataFlash .BIN and the ground-truth .jsonl

This module parses what arrives (and checks MAVLink 2 signatures when signing is on), filters what is
not for this vehicle, and steps the autopilot; the Simulator drives it from its one thread.

Frames: truth in the simulator frame (NED metres from the reference home). LOCAL_POSITION_NED and
SET_POSITION_TARGET_LOCAL_NED use the vehicle's own EKF origin, which is its home (as ArduPilot sets
the origin at the first GPS fix). Global positions are WGS84 with altitudes AMSL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.ardupilot import STATUSTEXT_MAX_CHARS, ModeReason, copter_mode_name
from lfscan_cli.mavlink_signing import (
    UNSIGNED_ACCEPTED_MSG_IDS,
    SignedLink,
    Verdict,
    is_disable_key,
    signing_timestamp,
)
from lfscan_cli.sim.autopilot import Autopilot
from lfscan_cli.sim.clock import SimClock
from lfscan_cli.sim.config import SimConfig
from lfscan_cli.sim.link import Link, LinkFaults
from lfscan_cli.sim.params import ParamStore, default_params
from lfscan_cli.sim.physics import Terrain
from lfscan_cli.sim.protocol import Protocol
from lfscan_cli.sim.telemetry import Telemetry
from lfscan_cli.sim.vehicle_log import VehicleLog

SIGNING_LINK_ID = 0
"""The link id of the vehicle's signed frames (ArduPilot uses its channel number; the simulator has one)."""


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
        self.clock = SimClock(t0_mono, t0_unix)
        host = config.udp_host if config.transport == "udp" else config.tcp_host
        self.link = Link(
            sysid,
            config.transport,
            host,
            config.port_of(sysid),
            LinkFaults(config.fault_of(sysid), t0_mono, config.seed * 1000 + sysid),
        )
        self.mav = mav.MAVLink(self, srcSystem=sysid, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.parsers: dict[Any, mav.MAVLink] = {}
        self.signing: SignedLink | None = None
        self.log = VehicleLog(log_stem, sysid, self.clock, config.log_rate_hz)
        self.params = ParamStore(default_params(config, sysid))
        self.autopilot = Autopilot(
            sysid,
            config,
            self._origin(origin_lla),
            terrain,
            self.clock,
            self.log,
            self.statustext,
            self._announce,
        )
        self.autopilot.apply_params(self.params.plain())
        self.telemetry = Telemetry(self.mav, self.autopilot, config, self.clock)
        self.protocol = Protocol(self)
        for name in self.params.names:
            self.log.parameter(None, name, self.params.values[name][0])
        self.log.mode(None, self.autopilot.mode, ModeReason.UNKNOWN)
        if config.signing_key is not None:
            self.set_signing_key(config.signing_key, signing_timestamp(t0_unix))

    @staticmethod
    def _origin(origin_lla: tuple[float, float, float]) -> tuple[float, float, float]:
        return (float(origin_lla[0]), float(origin_lla[1]), float(origin_lla[2]))

    # == pymavlink file interface: the MAVLink encoder writes packets here ========================
    def write(self, buf: bytes) -> None:
        self.link.send(self.clock.now, buf)

    def statustext(self, severity: int, text: str) -> None:
        """Send STATUSTEXT (and log it as MSG)."""
        self.mav.statustext_send(int(severity), text[:STATUSTEXT_MAX_CHARS].encode("ascii", "replace"))
        self.log.message(self.clock.now, text)

    def _announce(self, name: str) -> None:
        self.telemetry.send_now(name)

    # == signing ===================================================================================
    def set_signing_key(self, key: bytes | None, initial_timestamp: int) -> None:
        """Sign what we send and accept only correctly signed frames (None: signing off)."""
        if key is None:
            self.signing = None
            self.mav.signing.secret_key = None
            self.mav.signing.sign_outgoing = False
            return
        self.signing = SignedLink(key, SIGNING_LINK_ID, clock=lambda: self.clock.unix_s(self.clock.now))
        self.mav.signing.secret_key = bytes(key)
        self.mav.signing.link_id = SIGNING_LINK_ID
        self.mav.signing.timestamp = max(initial_timestamp, self.signing.timestamp())
        self.mav.signing.sign_outgoing = True

    def _signature_ok(self, m: Any) -> bool:
        """With signing on: True for a frame signed with our key and fresh; the rest is counted."""
        s = self.signing
        if s is None:
            return True
        verdict = s.verify(bytes(m.get_msgbuf()))
        if verdict is Verdict.OK:
            # Our next timestamps must stay ahead of every accepted one (MAVLink's rule).
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, s.timestamp())
            return True
        if verdict in (Verdict.UNSIGNED, Verdict.MAVLINK1) and m.get_msgId() in UNSIGNED_ACCEPTED_MSG_IDS:
            return True
        if verdict in (Verdict.UNSIGNED, Verdict.MAVLINK1):
            self.link.stats.rejected_unsigned += 1
        else:
            self.link.stats.rejected_signature += 1
        return False

    def _on_setup_signing(self, now: float, m: Any) -> None:
        # As ArduPilot: never while armed; an all-zero key with timestamp 0 switches signing off.
        if self.autopilot.armed:
            return
        key = bytes(m.secret_key)
        if is_disable_key(key, m.initial_timestamp):
            self.set_signing_key(None, 0)
        else:
            self.set_signing_key(key, int(m.initial_timestamp))

    # == receiving ===================================================================================
    def receive(self, now: float, chunk: bytes, source: Any) -> None:
        """Parse bytes from one source (a UDP socket or one TCP client); malformed input is skipped."""
        self.clock.now = now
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
        """Hand one message to the room it is for, if it is for us (and, with signing, signed)."""
        self.clock.now = now
        ts = getattr(m, "target_system", None)
        if ts is not None and ts not in (0, self.sysid):
            return
        if m.get_srcSystem() == self.sysid:
            return  # our own packets echoed back by a router
        if not self._signature_ok(m):
            return
        if m.get_type() == "SETUP_SIGNING":
            self._on_setup_signing(now, m)
            return
        self.protocol.handle(now, m)

    # == the loop's hooks ============================================================================
    def step(self, now: float, dt: float) -> None:
        """One physics step of dt seconds at monotonic time now."""
        self.clock.now = now
        self.autopilot.time_faults(now)
        self.protocol.run_deferred(now)
        self.autopilot.step(now, dt)

    def next_telemetry(self) -> float:
        return self.telemetry.next_due()

    def next_deferred(self) -> float | None:
        return self.protocol.next_deferred()

    def run_deferred(self, now: float) -> None:
        self.protocol.run_deferred(now)

    def send_due(self, now: float) -> None:
        self.clock.now = now
        self._signing_clock(now)
        self.telemetry.send_due(now)

    def _signing_clock(self, now: float) -> None:
        if self.signing is not None:
            # pymavlink only adds 1 per frame: keep our timestamps on the clock (as ArduPilot does from
            # GPS time), or a receiver that joins later refuses them as over a minute old.
            sig = self.mav.signing
            sig.timestamp = max(sig.timestamp, signing_timestamp(self.clock.unix_s(now)))

    def greet(self, now: float) -> None:
        """A heartbeat at once for a new client (MAVSDK treats a system as GENERIC until one arrives)."""
        self.clock.now = now
        self._signing_clock(now)
        self.telemetry.heartbeat(now)

    def log_due(self, now: float) -> None:
        self.log.due(now, self.autopilot)

    def flush(self) -> None:
        self.log.flush()

    def close(self) -> None:
        self.link.close()
        self.log.close()

    # == faults and state for the Simulator ===========================================================
    @property
    def home_lla(self) -> tuple[float, float, float]:
        return self.autopilot.home_lla

    @property
    def log_paths(self) -> tuple[Path, Path] | None:
        return self.log.paths

    def truth(self, now: float) -> VehicleTruth:
        ap = self.autopilot
        c = ap.copter
        lat, lon, alt = ap.to_lla(*c.position_ned_m)
        vn, ve, vd = c.velocity_ned
        h = ap.home_ned_m
        return VehicleTruth(
            sysid=self.sysid, time_s=now - self.clock.t0_mono, north_m=c.north_m, east_m=c.east_m,
            down_m=c.down_m, lat_deg=lat, lon_deg=lon, alt_m=alt, height_m=h[2] - c.down_m,
            vn_m_s=vn, ve_m_s=ve, vd_m_s=vd, yaw_deg=math.degrees(c.yaw_rad) % 360.0, mode=ap.mode,
            mode_name=copter_mode_name(ap.mode), armed=ap.armed, landed=ap.landed,
            landed_state=ap.landed_state(), battery_frac=ap.battery.remaining_frac,
            battery_v=ap.battery.voltage_v, home_north_m=h[0], home_east_m=h[1], home_down_m=h[2],
            home_lat_deg=ap.home_lla[0], home_lon_deg=ap.home_lla[1], home_alt_m=ap.home_lla[2],
            gps_ok=ap.gps_ok, collisions=ap.collisions, commands=ap.commands, target_ned_m=ap.target_ned_m,
        )  # fmt: skip


def _reset_parser(parser: Any) -> None:
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mav.HEADER_LEN_V1 + 2
