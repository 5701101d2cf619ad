"""The vehicle link: every MAVSDK call lfscan makes is in this module.

One `LinkHub` owns the single `mavsdk.Mavsdk` instance (configured as a ground station) and one
recording `Relay` per vehicle (see relay.py: MAVSDK gets `udpin://127.0.0.1:PORT`, the relay talks to
the vehicle and writes the tlog). `LinkHub.connect()` returns a `VehicleLink` for one vehicle, told
apart from the others by its MAVLink system id.

Threading (DESIGN.md): MAVSDK runs every subscription callback of every vehicle on ONE native thread.
The callbacks here only decode the message into the telemetry cache and notify a condition variable;
they never call back into MAVSDK, and no lock of this module is held while a MAVSDK call runs, so a
blocking MAVSDK call (commands, which wait for their COMMAND_ACK) can never deadlock the callback
thread. Commands are sent from the caller's thread.

ArduPilot semantics: modes are ArduCopter custom modes (GUIDED 4, RTL 6, LAND 9, BRAKE 17) set with
MAV_CMD_DO_SET_MODE and confirmed by the mode the vehicle reports in its HEARTBEAT; ArduCopter streams
nothing until asked, so `request_streams()` sets message intervals. Position targets are
SET_POSITION_TARGET_GLOBAL_INT in MAV_FRAME_GLOBAL_INT (altitude AMSL) and can only be sent as a
`CheckedTarget` that the safety shield (safety.py) produced.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from lfscan_cli.ardupilot import COPTER_MODE_NAMES as MODE_NAMES
from lfscan_cli.ardupilot import COPTER_MODES, MAV_RESULT_NAMES
from lfscan_cli.errors import FlightError, LinkError
from lfscan_cli.flight.relay import Relay, frame_sysid, is_autopilot_heartbeat, parse_gcs_out
from lfscan_cli.flight.runlog import EventLog, TlogWriter

if TYPE_CHECKING:  # pragma: no cover
    from lfscan_cli.flight.safety import CheckedTarget

log = logging.getLogger("lfscan.flight.link")
log.addHandler(logging.NullHandler())

# MAVLink ids used here.
MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_GPS_RAW_INT = 24
MSG_GLOBAL_POSITION_INT = 33
MSG_BATTERY_STATUS = 147
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
MAV_FRAME_GLOBAL_INT = 5
# SET_POSITION_TARGET type_mask: ignore accelerations (bits 6-8), yaw (10) and yaw rate (11);
# position only also ignores the velocity bits 3-5.
TYPE_MASK_POS = 0b1101_1111_1000
TYPE_MASK_POS_VEL = 0b1101_1100_0000

# SYS_STATUS onboard_control_sensors_* bits (MAV_SYS_STATUS_SENSOR) that say what ArduPilot still waits for.
SENSOR_AHRS = 0x200000
SENSOR_PREARM_CHECK = 0x10000000

AUTOPILOT_LISTEN_S = 2.5
"""With no system id given, listen this long after the first autopilot heartbeat for others (1 Hz each)."""

# Message rates requested by default, Hz. The follower loop is driven by the leader's position rate.
DEFAULT_STREAM_HZ: dict[int, float] = {
    MSG_GLOBAL_POSITION_INT: 20.0,
    MSG_SYS_STATUS: 2.0,
    MSG_GPS_RAW_INT: 2.0,
    MSG_EXTENDED_SYS_STATE: 2.0,
    MSG_HOME_POSITION: 0.5,
}


class WaitCancelled(FlightError):
    """A wait was cut short because a stop was requested (Ctrl-C, link loss, another vehicle's fault)."""


@dataclass
class VehicleState:
    """One vehicle's latest telemetry (a copy; NaN or None where nothing was received yet).

    Times are UNIX seconds of reception on this computer. Position is WGS84 with altitude AMSL.
    """

    sysid: int
    t_rx_unix_s: float = 0.0
    """Last message of any kind received."""
    t_heartbeat_unix_s: float = 0.0
    t_position_unix_s: float = 0.0
    """Reception time of the GLOBAL_POSITION_INT the position below comes from."""
    time_boot_ms: int = -1
    """The vehicle's time_boot_ms stamp of that GLOBAL_POSITION_INT."""
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_m: float = math.nan
    """Altitude AMSL, metres."""
    rel_alt_m: float = math.nan
    """Altitude above home, metres."""
    vn_m_s: float = math.nan
    ve_m_s: float = math.nan
    vd_m_s: float = math.nan
    armed: bool = False
    custom_mode: int = -1
    system_status: int = -1
    battery_frac: float = math.nan
    """Battery remaining in [0, 1] (SYS_STATUS.battery_remaining / 100), NaN if the vehicle does not say."""
    voltage_v: float = math.nan
    gps_fix_type: int = 0
    satellites: int = 0
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_alt_m: float = math.nan
    landed_state: int = 0
    """MAV_LANDED_STATE (0 undefined, 1 on ground, 2 in air, 3 taking off, 4 landing)."""
    positions: int = 0
    """GLOBAL_POSITION_INT messages received so far (with a position: lat = lon = 0 is no fix, left out)."""
    positions_without_fix: int = 0
    """GLOBAL_POSITION_INT messages with lat = lon = 0 (ArduPilot before its GPS fix): not positions."""
    sensors_present: int = 0
    """SYS_STATUS.onboard_control_sensors_present bits."""
    sensors_health: int = 0
    """SYS_STATUS.onboard_control_sensors_health bits."""

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.custom_mode, str(self.custom_mode))

    @property
    def has_position(self) -> bool:
        return self.positions > 0 and math.isfinite(self.lat_deg)

    @property
    def has_home(self) -> bool:
        return math.isfinite(self.home_lat_deg)

    @property
    def on_ground(self) -> bool:
        """Landed: the vehicle says so, or (when it reports no landed state) is within 0.5 m of home."""
        if self.landed_state == 1:
            return True
        if self.landed_state in (2, 3, 4):
            return False
        return math.isfinite(self.rel_alt_m) and abs(self.rel_alt_m) < 0.5

    def age_s(self, now_unix_s: float | None = None) -> float:
        """Seconds since anything was last received from this vehicle (inf if never)."""
        if self.t_rx_unix_s <= 0:
            return math.inf
        return (time.time() if now_unix_s is None else now_unix_s) - self.t_rx_unix_s


@dataclass
class PositionSample:
    """One received GLOBAL_POSITION_INT: reception time (UNIX s), WGS84 position (alt AMSL), NED velocity."""

    t_unix_s: float
    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float


def _silence_mavsdk_logging() -> None:
    """Route MAVSDK's own log lines to Python logging (the library must not print)."""
    from mavsdk import log_subscribe
    from mavsdk.logging import LogLevel

    def _cb(level: Any, message: str, file: str | None, line: int) -> bool:
        lvl = logging.DEBUG if level in (LogLevel.DEBUG, LogLevel.INFO) else logging.WARNING
        log.log(lvl, "mavsdk: %s", message)
        return True

    log_subscribe(_cb)


class LinkHub:
    """The one MAVSDK instance of a flight, its relays and the shared tlog."""

    def __init__(
        self,
        tlog: TlogWriter,
        events: EventLog | None = None,
        *,
        gcs_sysid: int = 255,
        signing_key: bytes | None = None,
        gcs_out: str | None = None,
    ) -> None:
        from mavsdk import Configuration, Mavsdk

        _silence_mavsdk_logging()
        self.tlog = tlog
        self.events = events
        # System id 255 / component 190 (MAV_COMP_ID_MISSIONPLANNER): ArduPilot's SYSID_MYGCS default,
        # so the vehicle's GCS failsafe counts lfscan's heartbeats.
        cfg = Configuration.create_manual(gcs_sysid, 190, True)
        self._sdk = Mavsdk(cfg)
        self._cfg = cfg
        self._relays: list[Relay] = []
        self._links: list[VehicleLink] = []
        self._closed = False
        self.signing_key = signing_key
        """MAVLink 2 signing key: the relays sign what MAVSDK sends and refuse unsigned frames."""
        self._gcs_out: tuple[socket.socket, tuple[str, int]] | None = None
        if gcs_out is not None:
            host, port = parse_gcs_out(gcs_out)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setblocking(False)
            self._gcs_out = (sock, (host, port))

    def connect(
        self,
        url: str,
        *,
        name: str,
        sysid: int | None = None,
        timeout_s: float = 15.0,
    ) -> VehicleLink:
        """Open `url` (through a recording relay) and return the link to the vehicle found on it.

        `sysid` None takes the system id of the one autopilot heard on that connection (listening
        AUTOPILOT_LISTEN_S after its first heartbeat; more than one is a LinkError naming them).
        Raises LinkError when no vehicle (with that system id) shows up within `timeout_s`.
        """
        out = self.connect_all([(url, name, sysid)], timeout_s=timeout_s)[0]
        if isinstance(out, BaseException):
            raise out
        return out

    def connect_all(
        self, specs: list[tuple[str, str, int | None]], *, timeout_s: float = 15.0
    ) -> list[VehicleLink | LinkError]:
        """`connect` for several (url, name, sysid) at once: all links listen at the same time.

        Returns per spec the link, or the LinkError that says why it is not there.
        """
        pending = [self._open(url, name, sysid, timeout_s) for url, name, sysid in specs]
        out: list[VehicleLink | LinkError] = []
        for p in pending:
            try:
                out.append(self._await(p))
            except LinkError as e:
                out.append(e)
        return out

    def _open(self, url: str, name: str, sysid: int | None, timeout_s: float) -> dict[str, Any]:
        from mavsdk import ConnectionResult

        seen: dict[int, float] = {}
        traffic = threading.Event()

        def on_frame(frame: bytes, t: float) -> None:
            traffic.set()
            # Heartbeat (msg id 0) from an autopilot component (1), CRC checked by the relay.
            if is_autopilot_heartbeat(frame):
                seen.setdefault(frame_sysid(frame), t)

        relay = Relay(
            url,
            self.tlog,
            name=name,
            on_vehicle_frame=on_frame,
            sysid=sysid,
            signing_key=self.signing_key,
            signing_link_id=len(self._relays),
            gcs_out=self._gcs_out,
        )
        deadline = time.monotonic() + timeout_s
        relay.start(connect_timeout_s=timeout_s)
        self._relays.append(relay)
        res = self._sdk.add_any_connection(relay.mavsdk_url)
        if res != ConnectionResult.SUCCESS:
            raise LinkError(f"{name}: MAVSDK cannot open {relay.mavsdk_url}: {ConnectionResult(res).name}")
        return {"url": url, "name": name, "sysid": sysid, "relay": relay, "seen": seen, "traffic": traffic,
                "deadline": deadline, "timeout_s": timeout_s}  # fmt: skip

    def _await(self, p: dict[str, Any]) -> VehicleLink:
        url, name, sysid, relay = p["url"], p["name"], p["sysid"], p["relay"]
        seen, traffic, deadline = p["seen"], p["traffic"], p["deadline"]
        want = sysid
        # Woken by the vehicle's traffic through the relay (MAVSDK discovers the system from it).
        while time.monotonic() < deadline:
            if want is None and seen:
                if len(seen) > 1:
                    raise LinkError(
                        f"{name}: more than one autopilot on {url} (system ids {', '.join(map(str, sorted(seen)))}): "
                        f"refusing to guess which is the {name}; pass --{name}-sysid"
                    )
                first = min(seen.values())
                if time.time() - first >= min(
                    AUTOPILOT_LISTEN_S, max(0.0, deadline - time.monotonic() - 0.5)
                ):
                    want = next(iter(seen))
                    relay.pin(want)
            if want is not None:
                for system in self._sdk.get_systems():
                    if system.get_system_id() == want and system.has_autopilot():
                        link = VehicleLink(self, system, want, name, relay)
                        self._links.append(link)
                        return link
                    system.destroy()
            traffic.clear()
            traffic.wait(timeout=max(0.0, min(0.5, deadline - time.monotonic())))
        what = f"system id {sysid}" if sysid is not None else "an autopilot"
        st = relay.stats
        if seen:
            got = f" (heard system ids {sorted(seen)})"
        elif st.other_autopilots:
            got = f" (heard only other autopilots: system ids {sorted(st.other_autopilots)})"
        elif st.unsigned_frames or st.bad_signature_frames:
            got = (
                f" ({st.unsigned_frames} unsigned and {st.bad_signature_frames} badly signed frames refused: "
                "is signing set up on the vehicle with this key? see lfscan signing setup)"
            )
        elif st.refused:
            got = f" ({st.refused} invalid datagrams/frames refused, no valid MAVLink)"
        else:
            got = " (nothing received)"
        raise LinkError(f"{name}: no heartbeat from {what} on {url} within {p['timeout_s']:g} s{got}")

    @property
    def links(self) -> list[VehicleLink]:
        """The links opened so far, in connection order."""
        return list(self._links)

    def close(self) -> None:
        """Unsubscribe, destroy MAVSDK, stop the relays. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for link in self._links:
            link._closing = True
        try:
            self._sdk.destroy()
        finally:
            for r in self._relays:
                r.stop()
            self._cfg.destroy()
            if self._gcs_out is not None:
                self._gcs_out[0].close()

    def relay_stats(self) -> dict[str, dict[str, Any]]:
        """Per relay (by link name): frames passed and refused, signing, ground-station copy."""
        return {r.name: {**r.stats.to_dict(), "signed": r.signing} for r in self._relays}


class VehicleLink:
    """One vehicle over MAVSDK: telemetry cache, waits, modes, arming, takeoff, position targets."""

    def __init__(self, hub: LinkHub, system: Any, sysid: int, name: str, relay: Relay) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkDirect

        self.hub = hub
        self.sysid = int(sysid)
        self.name = name
        self.relay = relay
        self._system = system
        self._direct = MavlinkDirect(system)
        self._cond = threading.Condition()
        self._state = VehicleState(sysid=self.sysid)
        self._params: dict[str, float] = {}
        self._param_count = 0
        self._statustext: list[tuple[float, str]] = []
        self.track: list[PositionSample] = []
        """Every position received, in order (appended by the callback; read after the flight)."""
        self._position_listeners: list[Callable[[VehicleState], None]] = []
        self._closing = False
        self._send_lock = threading.Lock()
        for msg in (
            "HEARTBEAT",
            "GLOBAL_POSITION_INT",
            "SYS_STATUS",
            "GPS_RAW_INT",
            "HOME_POSITION",
            "EXTENDED_SYS_STATE",
            "PARAM_VALUE",
            "STATUSTEXT",
        ):
            self._direct.subscribe_message(msg, self._on_message)

    # --- callback (MAVSDK's thread: decode, store, notify; nothing else) --------------------

    def _on_message(self, msg: Any, _ud: Any) -> None:
        if msg.system_id != self.sysid:
            return
        t = time.time()
        try:
            f = json.loads(msg.fields_json)
        except (ValueError, TypeError):
            return
        name = msg.message_name
        listeners: list[Callable[[VehicleState], None]] = []
        snap: VehicleState | None = None
        with self._cond:
            s = self._state
            s.t_rx_unix_s = t
            if name == "HEARTBEAT":
                if msg.component_id != 1:
                    return
                s.t_heartbeat_unix_s = t
                s.custom_mode = int(f.get("custom_mode", -1))
                s.armed = bool(int(f.get("base_mode", 0)) & 0x80)
                s.system_status = int(f.get("system_status", -1))
            elif name == "GLOBAL_POSITION_INT":
                if f["lat"] == 0 and f["lon"] == 0:
                    # ArduPilot sends (0, 0) until its GPS has a fix: no position, and never a track point.
                    s.positions_without_fix += 1
                    self._cond.notify_all()
                    return
                s.t_position_unix_s = t
                s.time_boot_ms = int(f.get("time_boot_ms", -1))
                s.lat_deg = f["lat"] * 1e-7
                s.lon_deg = f["lon"] * 1e-7
                s.alt_m = f["alt"] * 1e-3
                s.rel_alt_m = f["relative_alt"] * 1e-3
                s.vn_m_s = f["vx"] * 0.01
                s.ve_m_s = f["vy"] * 0.01
                s.vd_m_s = f["vz"] * 0.01
                s.positions += 1
                self.track.append(
                    PositionSample(
                        t, s.time_boot_ms, s.lat_deg, s.lon_deg, s.alt_m, s.vn_m_s, s.ve_m_s, s.vd_m_s
                    )
                )
                if self._position_listeners:
                    listeners = self._position_listeners
                    snap = replace(s)
            elif name == "SYS_STATUS":
                s.sensors_present = int(f.get("onboard_control_sensors_present", 0))
                s.sensors_health = int(f.get("onboard_control_sensors_health", 0))
                rem = int(f.get("battery_remaining", -1))
                s.battery_frac = rem / 100.0 if rem >= 0 else math.nan
                mv = int(f.get("voltage_battery", 65535))
                s.voltage_v = mv / 1000.0 if mv != 65535 else math.nan
            elif name == "GPS_RAW_INT":
                s.gps_fix_type = int(f.get("fix_type", 0))
                s.satellites = int(f.get("satellites_visible", 0))
            elif name == "HOME_POSITION":
                s.home_lat_deg = f["latitude"] * 1e-7
                s.home_lon_deg = f["longitude"] * 1e-7
                s.home_alt_m = f["altitude"] * 1e-3
            elif name == "EXTENDED_SYS_STATE":
                s.landed_state = int(f.get("landed_state", 0))
            elif name == "PARAM_VALUE":
                pid = str(f.get("param_id", "")).rstrip("\x00")
                self._params[pid] = float(f.get("param_value", math.nan))
                self._param_count = int(f.get("param_count", 0) or 0)
            elif name == "STATUSTEXT":
                self._statustext.append((t, str(f.get("text", "")).rstrip("\x00")))
            self._cond.notify_all()
        # Listeners get a copy and must themselves only store and notify (the follower loop does).
        for fn in listeners:
            fn(snap)  # type: ignore[arg-type]

    def add_position_listener(self, fn: Callable[[VehicleState], None]) -> None:
        """Call `fn(state_copy)` on MAVSDK's callback thread for every position; it must not block."""
        with self._cond:
            self._position_listeners = [*self._position_listeners, fn]

    def remove_position_listener(self, fn: Callable[[VehicleState], None]) -> None:
        with self._cond:
            self._position_listeners = [f for f in self._position_listeners if f is not fn]

    # --- reading ------------------------------------------------------------------------------

    def state(self) -> VehicleState:
        """A copy of the latest telemetry."""
        with self._cond:
            return replace(self._state)

    def statustexts(self, since_unix_s: float = 0.0) -> list[str]:
        with self._cond:
            return [txt for t, txt in self._statustext if t >= since_unix_s]

    def wait_update(self, timeout_s: float) -> None:
        """Return when the next message from this vehicle arrives, or after `timeout_s`."""
        with self._cond:
            self._cond.wait(timeout=max(0.0, timeout_s))

    def ned(
        self, origin_lla: tuple[float, float, float], s: VehicleState | None = None
    ) -> tuple[float, float, float]:
        """Position (north_m, east_m, down_m) from `origin_lla` (pymap3d), of `s` or the latest state."""
        import pymap3d

        s = s or self.state()
        n, e, d = pymap3d.geodetic2ned(s.lat_deg, s.lon_deg, s.alt_m, *origin_lla)
        return float(n), float(e), float(d)

    def wait_until(
        self,
        predicate: Callable[[VehicleState], bool],
        timeout_s: float,
        what: str,
        *,
        cancel: threading.Event | None = None,
        poll_s: float = 0.25,
    ) -> VehicleState:
        """Block until `predicate(state)` holds; FlightError after `timeout_s`, WaitCancelled if `cancel` is set.

        Woken by every message received (no fixed sleeps); `poll_s` only bounds how late a cancel
        or a timeout is noticed when the vehicle has gone quiet.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                s = replace(self._state)
                if predicate(s):
                    return s
                if cancel is not None and cancel.is_set():
                    raise WaitCancelled(f"{self.name}: stopped while waiting for {what}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise FlightError(f"{self.name}: timed out after {timeout_s:g} s waiting for {what}")
                self._cond.wait(timeout=min(left, poll_s))

    # --- sending ------------------------------------------------------------------------------

    def _message(self, name: str, fields: dict[str, Any]) -> Any:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        return MavlinkMessage(
            message_name=name,
            system_id=0,
            component_id=0,
            target_system_id=self.sysid,
            target_component_id=1,
            fields_json=json.dumps(fields),
        )

    def send_message(self, name: str, fields: dict[str, Any]) -> None:
        """Send one MAVLink message (fields by MAVLink name); LinkError if MAVSDK refuses."""
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError

        if self._closing:
            raise LinkError(f"{self.name}: link closed")
        try:
            self._direct.send_message(self._message(name, fields))
        except MavlinkDirectError as e:
            raise LinkError(f"{self.name}: cannot send {name}: {e.result.name}") from None

    def command_long(self, command: int, *params: float, attempts: int = 3) -> int:
        """Send COMMAND_LONG and return the MAV_RESULT of its COMMAND_ACK.

        MAVSDK retransmits until an ack arrives; on top of that up to `attempts` tries are made so
        that a lossy link does not fail a command. LinkError when no ack ever arrives.
        """
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError

        # JSON has no NaN: unused params go as 0, which ArduPilot reads as "not set" for these commands.
        p = [float(x) if math.isfinite(float(x)) else 0.0 for x in params] + [0.0] * (7 - len(params))
        fields: dict[str, float | int] = {
            "target_system": self.sysid,
            "target_component": 1,
            "command": int(command),
            "confirmation": 0,
        }
        fields.update({f"param{i + 1}": p[i] for i in range(7)})
        last = "no ack"
        for attempt in range(max(1, attempts)):
            if self._closing:
                raise LinkError(f"{self.name}: link closed")
            fields["confirmation"] = attempt
            try:
                ack = self._direct.send_command(self._message("COMMAND_LONG", fields))
            except MavlinkDirectError as e:
                last = e.result.name
                continue
            try:
                return int(json.loads(ack.fields_json).get("result", 4))
            except (ValueError, TypeError):
                last = "unreadable ack"
        raise LinkError(f"{self.name}: command {command} got no acknowledgement ({last})")

    def _command_ok(
        self,
        command: int,
        *params: float,
        what: str,
        attempts: int = 3,
        done: Callable[[VehicleState], bool] | None = None,
    ) -> None:
        """Send a command that must be accepted.

        `done(state)` says whether the command's effect is already visible: on a lossy link the
        ACCEPTED ack of a first try may be lost and a retry then be refused because the vehicle is
        already doing it (armed, climbing); such a refusal counts as success.
        """
        res = self.command_long(command, *params, attempts=attempts)
        if res == 0:
            return
        if done is not None:
            try:
                self.wait_until(done, 1.5, what)
                return
            except FlightError:
                pass
        raise FlightError(
            f"{self.name}: {what} refused ({MAV_RESULT_NAMES.get(res, res)}){self._last_text()}"
        )

    def _last_text(self) -> str:
        with self._cond:
            txt = self._statustext[-1][1] if self._statustext else ""
        return f": {txt}" if txt else ""

    def request_streams(self, rates_hz: dict[int, float] | None = None) -> dict[int, int]:
        """Ask for telemetry at `rates_hz` (message id -> Hz) with MAV_CMD_SET_MESSAGE_INTERVAL.

        Returns message id -> MAV_RESULT. Only GLOBAL_POSITION_INT is required; others may be refused.
        """
        out: dict[int, int] = {}
        for msg_id, hz in (rates_hz or DEFAULT_STREAM_HZ).items():
            interval_us = 1e6 / hz if hz > 0 else -1
            try:
                out[msg_id] = self.command_long(CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
            except LinkError:
                out[msg_id] = -1
        # The home position streams slowly; ask for it once now so pre-flight need not wait for it.
        try:
            self.command_long(CMD_REQUEST_MESSAGE, MSG_HOME_POSITION, attempts=1)
        except LinkError:
            pass
        if out.get(MSG_GLOBAL_POSITION_INT, 0) not in (0,):
            raise LinkError(
                f"{self.name}: vehicle refused to stream GLOBAL_POSITION_INT (result {out[MSG_GLOBAL_POSITION_INT]})"
            )
        return out

    def set_mode(self, mode: str, *, timeout_s: float = 10.0, cancel: threading.Event | None = None) -> None:
        """Switch to ArduCopter mode `mode` (name) and wait until the vehicle's heartbeat reports it.

        The command is repeated about once a second until confirmed, so a lost command or a link
        outage shorter than `timeout_s` does not fail the switch.
        """
        if mode not in COPTER_MODES:
            raise FlightError(f"unknown flight mode {mode!r} (known: {', '.join(COPTER_MODES)})")
        num = COPTER_MODES[mode]
        deadline = time.monotonic() + timeout_s
        refused: str | None = None
        while True:
            if self.state().custom_mode == num:
                return
            try:
                res = self.command_long(CMD_DO_SET_MODE, 1, num, attempts=1)
                if res not in (0, 5):
                    refused = MAV_RESULT_NAMES.get(res, str(res))
            except LinkError:
                pass
            try:
                self.wait_until(
                    lambda s: s.custom_mode == num,
                    min(1.0, max(0.05, deadline - time.monotonic())),
                    f"mode {mode}",
                    cancel=cancel,
                )
                return
            except WaitCancelled:
                raise
            except FlightError:
                if time.monotonic() >= deadline:
                    why = f" (vehicle answered {refused}{self._last_text()})" if refused else ""
                    raise FlightError(
                        f"{self.name}: mode {mode} not confirmed within {timeout_s:g} s, still {self.state().mode_name}{why}"
                    ) from None

    def arm(self, *, timeout_s: float = 10.0) -> None:
        """Arm and wait for the heartbeat to say armed (a refusal names the vehicle's pre-arm reason)."""
        t0 = time.time()
        try:
            self._command_ok(CMD_COMPONENT_ARM_DISARM, 1, what="arming", done=lambda s: s.armed)
        except FlightError as e:
            reason = self.prearm_reason(since_unix_s=t0 - 0.5)
            if reason and reason not in str(e):
                raise FlightError(f"{self.name}: arming refused: {reason}") from None
            raise
        self.wait_until(lambda s: s.armed, timeout_s, "arming")

    def prearm_reason(self, since_unix_s: float = 0.0) -> str | None:
        """The newest STATUSTEXT that says why arming fails ('PreArm: ...' or 'Arm: ...'), since then or ever."""
        with self._cond:
            texts = list(self._statustext)
        for bound in (since_unix_s, 0.0):
            for t, txt in reversed(texts):
                if t >= bound and (txt.startswith("PreArm") or txt.startswith("Arm:")):
                    return txt
        return None

    def not_ready(self, s: VehicleState | None = None) -> str | None:
        """What the vehicle still waits for before it can arm, as its telemetry says (None: nothing known).

        'GPS fix' (GPS_RAW_INT fix type < 3), 'EKF' (no position, no home, or the AHRS unhealthy in
        SYS_STATUS), 'pre-arm: <its STATUSTEXT>' (SYS_STATUS says its pre-arm checks fail).
        """
        s = s or self.state()
        if s.t_heartbeat_unix_s <= 0:
            return "heartbeat"
        if s.gps_fix_type < 3:
            return f"GPS fix (fix type {s.gps_fix_type}, {s.satellites} satellites)"
        if not s.has_position or not s.has_home:
            return "EKF (position and home)"
        if s.sensors_present & SENSOR_AHRS and not s.sensors_health & SENSOR_AHRS:
            return "EKF (AHRS not healthy)"
        if s.sensors_present & SENSOR_PREARM_CHECK and not s.sensors_health & SENSOR_PREARM_CHECK:
            return f"pre-arm: {self.prearm_reason() or 'checks not passed yet'}"
        return None

    def disarm(self, *, timeout_s: float = 5.0) -> None:
        """Disarm (only accepted on the ground) and wait for the heartbeat to say disarmed."""
        self._command_ok(CMD_COMPONENT_ARM_DISARM, 0, what="disarming", done=lambda s: not s.armed)
        self.wait_until(lambda s: not s.armed, timeout_s, "disarming")

    def takeoff(self, rel_alt_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to `rel_alt_m` above home (GUIDED and armed first)."""
        self._command_ok(
            CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float(rel_alt_m), what="takeoff",
            done=lambda s: s.landed_state in (2, 3) or (s.vd_m_s < -0.2 and s.rel_alt_m > 0.1),
        )  # fmt: skip

    def set_param(self, name: str, value: float, *, timeout_s: float = 5.0) -> None:
        """PARAM_SET and wait for the vehicle's PARAM_VALUE echo (ArduPilot encodes every type as a float)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._cond:
                self._params.pop(name, None)
            self.send_message(
                "PARAM_SET",
                {
                    "target_system": self.sysid,
                    "target_component": 1,
                    "param_id": name,
                    "param_value": float(value),
                    "param_type": 9,
                },
            )
            try:
                self.wait_until(
                    lambda s: name in self._params,
                    min(1.0, max(0.05, deadline - time.monotonic())),
                    f"parameter {name}",
                )
            except FlightError:
                continue
            got = self._params.get(name, math.nan)
            if math.isfinite(got) and abs(got - value) <= 1e-3 * max(1.0, abs(value)):
                return
            raise FlightError(f"{self.name}: parameter {name} set to {value:g} but vehicle reports {got:g}")
        raise FlightError(f"{self.name}: parameter {name} not acknowledged within {timeout_s:g} s")

    def param_names(self, *, timeout_s: float = 30.0, quiet_s: float = 2.0) -> set[str]:
        """Every parameter name the vehicle has (PARAM_REQUEST_LIST): the names this firmware knows.

        Done when as many names arrived as the vehicle's param_count says, or nothing new came for
        `quiet_s`; FlightError when nothing came at all within `timeout_s`.
        """
        with self._cond:
            self._params.clear()
            self._param_count = 0
        self.send_message("PARAM_REQUEST_LIST", {"target_system": self.sysid, "target_component": 1})
        deadline = time.monotonic() + timeout_s
        last_n, last_t = 0, time.monotonic()
        while time.monotonic() < deadline:
            self.wait_update(0.2)
            with self._cond:
                n, count = len(self._params), self._param_count
            if count and n >= count:
                break
            if n != last_n:
                last_n, last_t = n, time.monotonic()
            elif n and time.monotonic() - last_t > quiet_s:
                break
        with self._cond:
            names = set(self._params)
        if not names:
            raise FlightError(f"{self.name}: no parameter list within {timeout_s:g} s")
        return names

    def get_param(self, name: str, *, timeout_s: float = 3.0) -> float:
        """PARAM_REQUEST_READ and wait for its PARAM_VALUE; FlightError if none arrives."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._cond:
                self._params.pop(name, None)
            self.send_message(
                "PARAM_REQUEST_READ",
                {"target_system": self.sysid, "target_component": 1, "param_id": name, "param_index": -1},
            )
            try:
                self.wait_until(
                    lambda s: name in self._params,
                    min(1.0, max(0.05, deadline - time.monotonic())),
                    f"parameter {name}",
                )
                return self._params[name]
            except FlightError:
                continue
        raise FlightError(f"{self.name}: parameter {name} not received within {timeout_s:g} s")

    def send_target(self, target: CheckedTarget) -> float:
        """Send a shield-checked position target (SET_POSITION_TARGET_GLOBAL_INT, AMSL); returns send time.

        Only a `CheckedTarget` made by `safety.Shield` is accepted, so no target that the shield did
        not check for this vehicle can leave through this link.
        """
        from lfscan_cli.flight.safety import verify_checked

        verify_checked(target, self.sysid)
        vel = target.vel_ned_m_s
        fields = {
            "time_boot_ms": 0,
            "target_system": self.sysid,
            "target_component": 1,
            "coordinate_frame": MAV_FRAME_GLOBAL_INT,
            "type_mask": TYPE_MASK_POS if vel is None else TYPE_MASK_POS_VEL,
            "lat_int": int(round(target.lat_deg * 1e7)),
            "lon_int": int(round(target.lon_deg * 1e7)),
            "alt": float(target.alt_m),
            "vx": float(vel[0]) if vel is not None else 0.0,
            "vy": float(vel[1]) if vel is not None else 0.0,
            "vz": float(vel[2]) if vel is not None else 0.0,
            "afx": 0.0,
            "afy": 0.0,
            "afz": 0.0,
            "yaw": 0.0,
            "yaw_rate": 0.0,
        }
        with self._send_lock:
            self.send_message("SET_POSITION_TARGET_GLOBAL_INT", fields)
            return time.time()


@dataclass
class PairLinks:
    """The two links of a flight plus the hub they share."""

    hub: LinkHub
    leader: VehicleLink
    follower: VehicleLink
    extra: dict[str, Any] = field(default_factory=dict)

    def both(self) -> tuple[VehicleLink, VehicleLink]:
        return (self.leader, self.follower)
