"""MAVLink handling of one simulated copter: each received message or command to the room that acts on
it, with ArduCopter's answers (COMMAND_ACK for every command, UNSUPPORTED when unknown, PARAM_VALUE,
the mission protocol with an empty-but-storable mission, TIMESYNC).

Motion commands (position and velocity targets, reposition, takeoff) take effect after the configured
response delay (`SimConfig.response_delay_s`), through a queue the simulator loop drains.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.ardupilot import Severity
from lfscan_cli.sim.autopilot import (
    ACCEPTED,
    DENIED,
    FAILED,
    GUIDED,
    LAND,
    LOITER,
    RTL,
    UNSUPPORTED,
)
from lfscan_cli.sim.physics import Ned

if TYPE_CHECKING:  # pragma: no cover
    from lfscan_cli.sim.vehicle import SimVehicle


# SET_POSITION_TARGET type_mask bits.
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_YAW = 1 << 10
MISSION_TYPES = (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY)

PARAM_ALIASES = {"MAV_SYSID": "SYSID_THISMAV", "MAV_GCS_SYSID": "SYSID_MYGCS"}
"""ArduPilot 4.7 names of parameters this (4.5.7) simulator knows by their older names; a read or set
under the new name is answered under the new name, the parameter list keeps the 4.5 names."""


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


class Protocol:
    """Message and command handlers of one vehicle; `v` is the vehicle that owns the rooms."""

    def __init__(self, v: SimVehicle) -> None:
        self.v = v
        self.ap = v.autopilot
        self.mav = v.mav
        self._deferred: list[tuple[float, int, Callable[[], None]]] = []
        self._defer_seq = 0
        self.missions: dict[int, list[Any]] = {t: [] for t in MISSION_TYPES}
        self._upload: dict[str, Any] | None = None

    def handle(self, now: float, m: Any) -> None:
        """Dispatch one message addressed to us; exceptions from odd field values are contained."""
        fn = _HANDLERS.get(m.get_type())
        if fn is None:
            return
        try:
            fn(self, now, m)
        except Exception as e:  # noqa: BLE001 - a bad field must not kill the simulator thread
            self.v.statustext(Severity.WARNING, f"bad {m.get_type()}: {type(e).__name__}")

    # == the response-delay queue ======================================================================
    def defer(
        self,
        now: float,
        fn: Callable[[], None],
        what: str | None,
        target: Ned | None,
        delay_s: float | None = None,
    ) -> None:
        """Run fn after the response delay (motion commands) or at the next loop turn (delay_s=0)."""
        delay = self.v.cfg.response_delay_s if delay_s is None else delay_s
        recv_unix = self.v.clock.unix_s(now)

        def run() -> None:
            fn()
            if what is not None:
                self.v.log.command_applied(what, recv_unix, target, self.ap.home_ned_m)

        self._defer_seq += 1
        heapq.heappush(self._deferred, (now + delay, self._defer_seq, run))

    def next_deferred(self) -> float | None:
        return self._deferred[0][0] if self._deferred else None

    def run_deferred(self, now: float) -> None:
        while self._deferred and self._deferred[0][0] <= now:
            _, _, fn = heapq.heappop(self._deferred)
            self.v.clock.now = now
            fn()

    # == heartbeats ====================================================================================
    def _on_heartbeat(self, now: float, m: Any) -> None:
        self.ap.gcs_heartbeat(now, m.get_srcSystem())

    # == commands ======================================================================================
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
        self.ap.commands += 1
        fn = _COMMANDS.get(c.command)
        result = UNSUPPORTED if fn is None else fn(self, now, c)
        self.mav.command_ack_send(c.command, result, 0, 0, c.src[0], c.src[1])
        self.v.log.command(now, c, result)

    def _cmd_arm(self, now: float, c: Cmd) -> int:
        return self.ap.arm_command(now, c.p1 >= 0.5, c.p2)

    def _cmd_set_mode(self, now: float, c: Cmd) -> int:
        if not int(c.p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return DENIED
        return self.ap.set_mode(now, int(c.p2))

    def _cmd_takeoff(self, now: float, c: Cmd) -> int:
        refused = self.ap.takeoff_check()
        if refused is not None:
            return refused
        alt = c.z
        if c.is_int and c.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            alt = c.z - self.ap.home_lla[2]
        target = self.ap.takeoff_target(alt)
        self.defer(now, lambda: self.ap.start_takeoff(target), "takeoff", target)
        return ACCEPTED

    def _cmd_rtl(self, now: float, c: Cmd) -> int:
        return self.ap.set_mode(now, RTL)

    def _cmd_land(self, now: float, c: Cmd) -> int:
        return self.ap.set_mode(now, LAND)

    def _cmd_loiter_unlim(self, now: float, c: Cmd) -> int:
        return self.ap.set_mode(now, LOITER)

    def _cmd_reposition(self, now: float, c: Cmd) -> int:
        ap = self.ap
        change_mode = int(c.p2) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if ap.mode != GUIDED:
            # As ArduCopter: outside GUIDED only with MAV_DO_REPOSITION_FLAGS_CHANGE_MODE set.
            if not change_mode or ap.landed:
                return DENIED
            ap.set_mode(now, GUIDED)
        if not ap.armed or ap.landed:
            return DENIED
        if math.isnan(c.x) or math.isnan(c.y) or (c.x == 0 and c.y == 0):
            return DENIED
        tgt = ap.global_to_ned(c.x, c.y, c.z, c.frame)
        if tgt is None:
            return UNSUPPORTED
        speed = c.p1 if c.p1 > 0 else None
        yaw = None if math.isnan(c.p4) else math.radians(c.p4)
        self.defer(now, lambda: ap.set_target(tgt, None, yaw, speed), "reposition", tgt)
        return ACCEPTED

    def _cmd_change_speed(self, now: float, c: Cmd) -> int:
        self.ap.set_speed(c.p2)
        return ACCEPTED

    def _cmd_condition_yaw(self, now: float, c: Cmd) -> int:
        self.ap.set_yaw(c.p1, relative=c.p4 >= 0.5, clockwise=not c.p3 < 0)
        return ACCEPTED

    def _cmd_set_message_interval(self, now: float, c: Cmd) -> int:
        return ACCEPTED if self.v.telemetry.set_interval(now, int(c.p1), c.p2) else FAILED

    def _cmd_get_message_interval(self, now: float, c: Cmd) -> int:
        iv = self.v.telemetry.interval_us(int(c.p1))
        if iv is None:
            return FAILED
        self.mav.message_interval_send(int(c.p1), iv)
        return ACCEPTED

    def _cmd_request_message(self, now: float, c: Cmd) -> int:
        tel = self.v.telemetry
        name = tel.requestable(int(c.p1))
        if name is None:
            return FAILED
        # The ack goes first as ArduPilot does; send the message right after it.
        self.defer(now, lambda: tel.send_now(name), None, None, delay_s=0.0)
        return ACCEPTED

    def _cmd_autopilot_caps(self, now: float, c: Cmd) -> int:
        self.defer(now, lambda: self.v.telemetry.send_now("AUTOPILOT_VERSION"), None, None, delay_s=0.0)
        return ACCEPTED

    def _cmd_get_home(self, now: float, c: Cmd) -> int:
        if not self.ap.gps_ok:
            return FAILED
        self.defer(now, lambda: self.v.telemetry.send_now("HOME_POSITION"), None, None, delay_s=0.0)
        return ACCEPTED

    def _cmd_set_home(self, now: float, c: Cmd) -> int:
        if c.p1 >= 0.5:
            self.ap.set_home(None)
        else:
            tgt = self.ap.global_to_ned(c.x, c.y, c.z, c.frame if c.is_int else mav.MAV_FRAME_GLOBAL)
            if tgt is None:
                return UNSUPPORTED
            self.ap.set_home(tgt)
        self.v.telemetry.home_position(now)
        return ACCEPTED

    def _cmd_mission_start(self, now: float, c: Cmd) -> int:
        self.v.statustext(Severity.WARNING, "Missions are not supported by the lfscan simulator")
        return FAILED

    # == position targets and SET_MODE ================================================================
    def _on_set_position_target_local_ned(self, now: float, m: Any) -> None:
        ap = self.ap
        ap.commands += 1
        if ap.mode != GUIDED:
            return
        mask = m.type_mask
        pos = None if mask & IGNORE_POS == IGNORE_POS else (m.x, m.y, m.z)
        vel = None if mask & IGNORE_VEL == IGNORE_VEL else (m.vx, m.vy, m.vz)
        yaw = None if mask & IGNORE_YAW else m.yaw
        c = ap.copter
        h = ap.home_ned_m
        frame = m.coordinate_frame
        if frame == mav.MAV_FRAME_LOCAL_NED:
            if pos is not None:
                pos = (h[0] + pos[0], h[1] + pos[1], h[2] + pos[2])
        elif frame == mav.MAV_FRAME_LOCAL_OFFSET_NED:
            if pos is not None:
                pos = (c.north_m + pos[0], c.east_m + pos[1], c.down_m + pos[2])
        elif frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED, mav.MAV_FRAME_BODY_FRD):
            cy, sy = math.cos(c.yaw_rad), math.sin(c.yaw_rad)
            if pos is not None:
                pos = (
                    c.north_m + cy * pos[0] - sy * pos[1],
                    c.east_m + sy * pos[0] + cy * pos[1],
                    c.down_m + pos[2],
                )
            if vel is not None:
                vel = (cy * vel[0] - sy * vel[1], sy * vel[0] + cy * vel[1], vel[2])
        else:
            return
        if pos is not None and any(math.isnan(x) for x in pos):
            return
        self._guided_target(now, pos, vel, yaw, "local_ned")

    def _on_set_position_target_global_int(self, now: float, m: Any) -> None:
        ap = self.ap
        ap.commands += 1
        if ap.mode != GUIDED:
            return
        mask = m.type_mask
        pos = None
        if mask & IGNORE_POS != IGNORE_POS:
            pos = ap.global_to_ned(m.lat_int / 1e7, m.lon_int / 1e7, m.alt, m.coordinate_frame)
            if pos is None:
                return
        vel = None if mask & IGNORE_VEL == IGNORE_VEL else (m.vx, m.vy, m.vz)
        yaw = None if mask & IGNORE_YAW else m.yaw
        self._guided_target(now, pos, vel, yaw, "global_int")

    def _guided_target(
        self, now: float, pos: Ned | None, vel: Ned | None, yaw: float | None, what: str
    ) -> None:
        h = self.ap.home_ned_m
        rel = (pos[0] - h[0], pos[1] - h[1], pos[2] - h[2]) if pos is not None else None
        self.v.log.guided_target(now, rel, vel)
        self.defer(now, lambda: self.ap.set_target(pos, vel, yaw), what, pos)

    def _on_set_mode(self, now: float, m: Any) -> None:
        self.ap.commands += 1
        if not m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = DENIED
        else:
            result = self.ap.set_mode(now, int(m.custom_mode))
        self.mav.command_ack_send(
            mav.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
        )

    # == parameters ===================================================================================
    def _send_param(self, name: str, as_name: str | None = None) -> None:
        params = self.v.params
        v, t = params.values[name]
        self.mav.param_value_send(
            (as_name or name).encode(), float(v), t, len(params.names), params.names.index(name)
        )

    def _on_param_request_list(self, now: float, m: Any) -> None:
        for name in self.v.params.names:
            self._send_param(name)

    def _on_param_request_read(self, now: float, m: Any) -> None:
        names = self.v.params.names
        if m.param_index >= 0:
            if m.param_index < len(names):
                self._send_param(names[m.param_index])
            return
        asked = _param_id(m.param_id)
        name = PARAM_ALIASES.get(asked, asked)
        if name in self.v.params.values:
            self._send_param(name, asked)

    def _on_param_set(self, now: float, m: Any) -> None:
        asked = _param_id(m.param_id)
        name = PARAM_ALIASES.get(asked, asked)
        params = self.v.params
        if name not in params.values or math.isnan(m.param_value) or math.isinf(m.param_value):
            return
        value = params.set(name, float(m.param_value))
        self.ap.apply_params(params.plain())
        self._send_param(name, asked)
        self.v.log.parameter(now, name, value)

    # == missions (stored, not flown) ==================================================================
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
            self.missions = {t: [] for t in MISSION_TYPES}
        else:
            self.missions[mt] = []
        self.mav.mission_ack_send(m.get_srcSystem(), m.get_srcComponent(), mav.MAV_MISSION_ACCEPTED, mt)

    def _on_mission_set_current(self, now: float, m: Any) -> None:
        pass

    # == streams, timesync, signing ====================================================================
    def _on_request_data_stream(self, now: float, m: Any) -> None:
        self.v.telemetry.request_data_stream(now, m.req_stream_id, m.req_message_rate, m.start_stop != 0)

    def _on_timesync(self, now: float, m: Any) -> None:
        if m.tc1 == 0:
            self.mav.timesync_send(
                int(self.v.clock.unix_s(now) * 1e9), m.ts1, m.get_srcSystem(), m.get_srcComponent()
            )


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


_HANDLERS: dict[str, Callable[[Protocol, float, Any], None]] = {
    "HEARTBEAT": Protocol._on_heartbeat,
    "COMMAND_LONG": Protocol._on_command_long,
    "COMMAND_INT": Protocol._on_command_int,
    "SET_MODE": Protocol._on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": Protocol._on_set_position_target_local_ned,
    "SET_POSITION_TARGET_GLOBAL_INT": Protocol._on_set_position_target_global_int,
    "PARAM_REQUEST_LIST": Protocol._on_param_request_list,
    "PARAM_REQUEST_READ": Protocol._on_param_request_read,
    "PARAM_SET": Protocol._on_param_set,
    "MISSION_REQUEST_LIST": Protocol._on_mission_request_list,
    "MISSION_REQUEST_INT": Protocol._on_mission_request_int,
    "MISSION_REQUEST": Protocol._on_mission_request_int,
    "MISSION_COUNT": Protocol._on_mission_count,
    "MISSION_ITEM_INT": Protocol._on_mission_item,
    "MISSION_ITEM": Protocol._on_mission_item,
    "MISSION_CLEAR_ALL": Protocol._on_mission_clear_all,
    "MISSION_SET_CURRENT": Protocol._on_mission_set_current,
    "REQUEST_DATA_STREAM": Protocol._on_request_data_stream,
    "TIMESYNC": Protocol._on_timesync,
}

_COMMANDS: dict[int, Callable[[Protocol, float, Cmd], int]] = {
    mav.MAV_CMD_COMPONENT_ARM_DISARM: Protocol._cmd_arm,
    mav.MAV_CMD_DO_SET_MODE: Protocol._cmd_set_mode,
    mav.MAV_CMD_NAV_TAKEOFF: Protocol._cmd_takeoff,
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: Protocol._cmd_rtl,
    mav.MAV_CMD_NAV_LAND: Protocol._cmd_land,
    mav.MAV_CMD_NAV_LOITER_UNLIM: Protocol._cmd_loiter_unlim,
    mav.MAV_CMD_DO_REPOSITION: Protocol._cmd_reposition,
    mav.MAV_CMD_DO_CHANGE_SPEED: Protocol._cmd_change_speed,
    mav.MAV_CMD_CONDITION_YAW: Protocol._cmd_condition_yaw,
    mav.MAV_CMD_SET_MESSAGE_INTERVAL: Protocol._cmd_set_message_interval,
    mav.MAV_CMD_GET_MESSAGE_INTERVAL: Protocol._cmd_get_message_interval,
    mav.MAV_CMD_REQUEST_MESSAGE: Protocol._cmd_request_message,
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Protocol._cmd_autopilot_caps,
    mav.MAV_CMD_GET_HOME_POSITION: Protocol._cmd_get_home,
    mav.MAV_CMD_DO_SET_HOME: Protocol._cmd_set_home,
    mav.MAV_CMD_MISSION_START: Protocol._cmd_mission_start,
}
