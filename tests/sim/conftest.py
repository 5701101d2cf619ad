"""Fixtures for the simulator tests: a fast configuration, free ports, a small pymavlink client."""

from __future__ import annotations

import random
import socket
import time
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.sim import SimConfig

GCS_SYSID = 250


def free_udp_base(count: int) -> int:
    """A base port with `count` consecutive free UDP ports (and TCP ports for TCP tests)."""
    rng = random.Random()
    for _ in range(200):
        # Below Linux's ephemeral range (32768-60999): a port found free there can be taken a moment
        # later by any parallel test's unbound UDP socket (a CI run failed so: EADDRINUSE at the bind).
        base = rng.randrange(20000, 32000 - count)
        socks = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("0.0.0.0", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP ports")


def free_tcp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def fast_config(**kw: Any) -> SimConfig:
    """Copters that fly fast and boot in a second, so real-time tests stay short."""
    base = dict(
        vehicles=1,
        gps_warmup_s=1.0,
        speed_m_s=12.0,
        speed_up_m_s=8.0,
        speed_down_m_s=6.0,
        accel_m_s2=8.0,
        accel_z_m_s2=8.0,
        land_speed_m_s=3.0,
        pos_gain_xy=3.0,
        pos_gain_z=3.0,
        land_alt_low_m=3.0,
        rtl_alt_m=12.0,
        rtl_loiter_s=0.0,
        land_disarm_s=0.3,
        wind_gust_m_s=0.0,
        logs_dir=None,
    )
    base.update(kw)
    if "udp_port_base" not in kw and base.get("transport", "udp") == "udp":
        base["udp_port_base"] = free_udp_base(int(base["vehicles"]))
    return SimConfig(**base)


class Client:
    """An independent pymavlink ground station on one vehicle's UDP port."""

    def __init__(self, port: int, target: int = 1):
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=GCS_SYSID, dialect="ardupilotmega"
        )
        self.target = target
        self.statustexts: list[str] = []
        self.last: dict[str, Any] = {}

    def close(self) -> None:
        self.conn.close()

    def recv(self, types: str | list[str], timeout_s: float, cond=None, *, latest: bool = False) -> Any:
        """The next message of `types` (satisfying cond) within timeout_s, else AssertionError.

        latest=True also accepts the last one already received (a state that holds, like a mode).
        """
        end = time.monotonic() + timeout_s
        types_l = [types] if isinstance(types, str) else list(types)
        if latest:
            for t in types_l:
                m = self.last.get(t)
                if m is not None and (cond is None or cond(m)):
                    return m
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {types_l} within {timeout_s} s")
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.5))
            if m is None:
                continue
            if m.get_srcSystem() == self.target:
                self.last[m.get_type()] = m
            if m.get_type() == "STATUSTEXT":
                self.statustexts.append(m.text)
            if m.get_type() in types_l and (cond is None or cond(m)):
                return m

    def wait_link(self, timeout_s: float = 5.0) -> Any:
        """Any message from the vehicle (the link is up and the vehicle knows our address)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.5)
            if m is not None and m.get_srcSystem() == self.target:
                self.last[m.get_type()] = m
                # A GCS heartbeat, as ground stations send: the vehicle greets a new peer with its own.
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                return m
        raise AssertionError(f"nothing from system {self.target} within {timeout_s} s")

    def wait_heartbeat(self, timeout_s: float = 5.0) -> Any:
        return self.recv("HEARTBEAT", timeout_s, lambda m: m.get_srcSystem() == self.target)

    def drain(self) -> None:
        """Read what is queued: a socket left unread overflows and the kernel drops new packets (acks)."""
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def command(self, command: int, *params: float, target: int | None = None, timeout_s: float = 3.0) -> int:
        """COMMAND_LONG; returns the MAV_RESULT of its COMMAND_ACK."""
        self.drain()
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(target or self.target, 1, command, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout_s, lambda m: m.command == command)
        return int(ack.result)


@pytest.fixture
def client_factory():
    made: list[Client] = []

    def make(port: int, target: int = 1) -> Client:
        c = Client(port, target)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
