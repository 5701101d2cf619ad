"""Setting up MAVLink 2 signing on a vehicle: SETUP_SIGNING, then proof that it signs with the key.

`setup_signing(url, key, sysid)` connects with pymavlink (the same URLs as the flight: udpin://,
udpout://, tcpout://, tcpin://), waits for the autopilot's heartbeat, sends SETUP_SIGNING with the
key and the current signing timestamp (ArduPilot stores the key and refuses it while armed; the
embedded simulator does the same), and then waits for a heartbeat from the vehicle that carries a
valid signature with that key. A vehicle already signing with another key does not answer an
unsigned setup on a non-USB link: that is reported, not guessed around.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from lfscan_cli.errors import LinkError
from lfscan_cli.flight.relay import parse_url


def pymavlink_url(url: str) -> str:
    """A MAVSDK-style URL (udpin://H:P, tcpout://H:P, ...) as pymavlink's connection string."""
    ep = parse_url(url)
    kind = {"udpin": "udpin", "udpout": "udpout", "tcpout": "tcp", "tcpin": "tcpin"}[ep.kind]
    return f"{kind}:{ep.host}:{ep.port}"


@dataclass
class SigningSetup:
    """What `setup_signing` did for one vehicle."""

    url: str
    sysid: int
    armed: bool
    signed_heartbeat: bool
    """A heartbeat signed with the key came back: the vehicle signs, so it checks too."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "url": self.url,
            "sysid": self.sysid,
            "armed": self.armed,
            "signed_heartbeat": self.signed_heartbeat,
        }


def setup_signing(url: str, key: bytes, *, sysid: int | None = None, timeout_s: float = 15.0) -> SigningSetup:
    """Send SETUP_SIGNING with `key` to the autopilot on `url` and confirm it signs (LinkError if not)."""
    from pymavlink import mavutil

    from lfscan_cli.mavlink_signing import SignedLink, Verdict, signing_timestamp

    checker = SignedLink(key, link_id=0)
    try:
        conn = mavutil.mavlink_connection(
            pymavlink_url(url), source_system=255, source_component=190, autoreconnect=False
        )
    except OSError as e:
        raise LinkError(f"cannot open {url}: {e.strerror or e}") from None
    try:
        deadline = time.monotonic() + timeout_s
        hb = None
        while time.monotonic() < deadline:
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # a GCS heartbeat: udpout/tcp peers start talking
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if m is not None and m.get_srcComponent() == 1 and (sysid is None or m.get_srcSystem() == sysid):
                hb = m
                break
        if hb is None:
            raise LinkError(
                f"no heartbeat from {'system ' + str(sysid) if sysid else 'an autopilot'} on {url} within {timeout_s:g} s"
            )
        target = hb.get_srcSystem()
        armed = bool(hb.base_mode & 0x80)
        if armed:
            raise LinkError(f"system {target} on {url} is armed: signing can only be set up on the ground")
        ts = signing_timestamp(time.time())
        sent = 0
        signed = False
        while time.monotonic() < deadline and not signed:
            if sent < 5:
                conn.mav.setup_signing_send(target, 1, key, ts)
                sent += 1
            m = conn.recv_match(blocking=True, timeout=0.5)
            while m is not None:
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == target and m.get_srcComponent() == 1:
                    if checker.verify(bytes(m.get_msgbuf())) is Verdict.OK:
                        signed = True
                        break
                m = conn.recv_match(blocking=False)
        if not signed:
            raise LinkError(
                f"system {target} on {url} did not start signing with the key within {timeout_s:g} s "
                "(a vehicle already signing with another key refuses an unsigned SETUP_SIGNING)"
            )
        return SigningSetup(url, int(target), armed, signed)
    finally:
        conn.close()
