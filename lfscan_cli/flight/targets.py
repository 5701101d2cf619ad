"""The one way a position target leaves lfscan: shield-check it, send it, log it.

Every caller (the mission's leader steps and formation, holds, the RTL reposition, the follower loop,
`lfscan orbit`) goes through `send_checked`, so each target sent has exactly one `events.jsonl` line
with its UNIX send time, the vehicle's system id and the checked position in NED and WGS84.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from lfscan_cli.flight.link import VehicleLink
from lfscan_cli.flight.safety import CheckedTarget, Shield


def send_checked(
    link: VehicleLink,
    shield: Shield,
    events: Any,
    kind: str,
    target_ned: Sequence[float],
    current_ned: Sequence[float] | None,
    *,
    vel_ned_m_s: Sequence[float] | None = None,
    **fields: Any,
) -> tuple[CheckedTarget, float]:
    """Check `target_ned` for `link`'s vehicle (path from `current_ned`), send it, log event `kind`.

    Returns (the checked target, its UNIX send time). SafetyError (nothing sent, nothing logged)
    when the shield refuses it. `fields` are added to the event.
    """
    vel = None if vel_ned_m_s is None else tuple(float(x) for x in vel_ned_m_s)
    ct = shield.check(
        link.sysid,
        tuple(float(x) for x in target_ned),
        None if current_ned is None else tuple(float(x) for x in current_ned),
        vel,  # type: ignore[arg-type]
    )
    t_send = link.send_target(ct)
    extra = {"vel_ned_m_s": list(vel)} if vel is not None else {}
    events.log(
        kind,
        t_unix_s=t_send,
        sysid=link.sysid,
        **fields,
        north_m=ct.north_m,
        east_m=ct.east_m,
        down_m=ct.down_m,
        lat_deg=ct.lat_deg,
        lon_deg=ct.lon_deg,
        alt_m=ct.alt_m,
        **extra,
    )
    return ct, t_send
