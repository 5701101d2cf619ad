"""One-off pair operations on flying vehicles: orbit the follower around the leader, RTL both.

Both connect through the same recording relays and MAVSDK link as a mission and write a small run
folder (flight.tlog, events.jsonl, summary.json) so what was sent can be checked afterwards.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.ardupilot import CopterMode
from lfscan_cli.atomic import atomic_write_json
from lfscan_cli.errors import FlightError, LfscanError, LinkError, SafetyError
from lfscan_cli.flight.link import (
    DEFAULT_STREAM_HZ,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_SYS_STATUS,
    LinkHub,
    VehicleLink,
    WaitCancelled,
)
from lfscan_cli.flight.relay import check_urls
from lfscan_cli.flight.run_folder import RunFolder
from lfscan_cli.flight.safety import SafetyConfig, Shield
from lfscan_cli.flight.targets import send_checked
from lfscan_cli.world import World

# What `rtl` waits on: the landed state (EXTENDED_SYS_STATE) and position (above home), Hz.
RTL_STREAM_HZ = {MSG_GLOBAL_POSITION_INT: 5.0, MSG_EXTENDED_SYS_STATE: 2.0, MSG_SYS_STATUS: 1.0}


def _connect_pair(
    hub: LinkHub,
    leader_url: str,
    follower_url: str,
    leader_sysid: int | None,
    follower_sysid: int | None,
    timeout_s: float,
) -> tuple[VehicleLink, VehicleLink]:
    got = hub.connect_all(
        [(leader_url, "leader", leader_sysid), (follower_url, "follower", follower_sysid)],
        timeout_s=timeout_s,
    )
    for g in got:
        if isinstance(g, BaseException):
            raise g
    leader, follower = got  # type: ignore[misc]
    if leader.sysid == follower.sysid:
        raise FlightError(f"leader and follower both report system id {leader.sysid}")
    return leader, follower


def _local_shield(center_lla: tuple[float, float, float], radius_m: float, alt_m: float) -> Shield:
    """A shield over an empty box around the leader (no world given): keeps the arc near the pair.

    The box spans the orbit radius + 10 m horizontally and +-5 m around the orbit altitude; there is
    no terrain in it, so only the geometry is checked.
    """
    import pymap3d

    half = radius_m + 10.0
    lat, lon, _ = pymap3d.ned2geodetic(-half, -half, 0.0, center_lla[0], center_lla[1], alt_m - 5.0)
    size = int(math.ceil(2 * half))
    world = World(
        occupied=np.zeros((size, size, 10), dtype=bool),
        voxel_m=1.0,
        origin_lla=(float(lat), float(lon), alt_m - 5.0),
    )
    return Shield(world, SafetyConfig(geofence_margin_m=1.0, min_up_m=1.0, max_up_m=9.0))


def orbit(
    leader_url: str,
    follower_url: str,
    *,
    direction: int,
    steps: int,
    run_dir: Path,
    world: World | None = None,
    safety: SafetyConfig | None = None,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
    connect_timeout_s: float = 15.0,
    step_timeout_s: float = 60.0,
    rate_hz: float = 10.0,
    tolerance_m: float = 1.0,
    stop: threading.Event | None = None,
    force: bool = False,
    signing_key: bytes | None = None,
) -> dict[str, Any]:
    """Fly the follower `steps` x 45 degrees around the hovering leader (+1 clockwise, -1 counter-clockwise).

    The arc keeps the follower's current distance and altitude. With `world`, every arc target and
    the path to it are checked on the world (occupied voxels, mission volume); without, only against
    a box around the pair. Both must be armed, airborne and in GUIDED. The leader gets no command.
    """
    if direction not in (1, -1):
        raise FlightError("orbit direction must be clockwise (+1) or counter-clockwise (-1)")
    if not 1 <= steps <= 8:
        raise FlightError(f"orbit steps must be 1..8 (x 45 degrees), got {steps}")
    if not (math.isfinite(connect_timeout_s) and connect_timeout_s > 0):
        raise FlightError(f"connect timeout must be > 0 s, got {connect_timeout_s}")
    check_urls(leader_url, follower_url)
    stop = stop or threading.Event()
    folder = RunFolder(run_dir, force=force).open()
    assert folder.tlog is not None and folder.events is not None
    events = folder.events
    hub = LinkHub(folder.tlog, events, signing_key=signing_key)
    t0 = time.time()
    try:
        leader, follower = _connect_pair(
            hub, leader_url, follower_url, leader_sysid, follower_sysid, connect_timeout_s
        )
        for link in (leader, follower):
            link.request_streams(DEFAULT_STREAM_HZ)
        ls = leader.wait_until(
            lambda s: s.has_position and s.t_heartbeat_unix_s > 0, 10.0, "leader telemetry"
        )
        fs = follower.wait_until(
            lambda s: s.has_position and s.t_heartbeat_unix_s > 0, 10.0, "follower telemetry"
        )
        for name, s in (("leader", ls), ("follower", fs)):
            if not s.armed or s.on_ground or s.custom_mode != CopterMode.GUIDED:
                raise FlightError(
                    f"the {name} must be flying in GUIDED (it is {s.mode_name}, armed {s.armed}, on ground {s.on_ground})"
                )
        if world is not None:
            shield = Shield(world, safety or SafetyConfig())
            origin = world.origin_lla
        else:
            import pymap3d

            fn, fe, _ = pymap3d.geodetic2ned(
                fs.lat_deg, fs.lon_deg, fs.alt_m, ls.lat_deg, ls.lon_deg, ls.alt_m
            )
            shield = _local_shield((ls.lat_deg, ls.lon_deg, ls.alt_m), math.hypot(fn, fe), fs.alt_m)
            origin = shield.world.origin_lla
        c = np.array(leader.ned(origin, ls))
        f = np.array(follower.ned(origin, fs))
        rel = f - c
        radius = float(math.hypot(rel[0], rel[1]))
        if radius < 1.0:
            raise FlightError(f"the follower is {radius:.1f} m from the leader: too close to orbit")
        th0 = math.atan2(rel[1], rel[0])  # bearing from north, clockwise positive (east)
        bearing0 = math.degrees(th0) % 360.0
        events.log("orbit_start", direction=direction, steps=steps, radius_m=radius, bearing_deg=bearing0)
        period = 1.0 / rate_hz
        sent = 0
        for k in range(steps):
            a0 = th0 + direction * k * math.pi / 4
            wps = [
                np.array([c[0] + radius * math.cos(a0 + direction * j * math.radians(5.0)),
                          c[1] + radius * math.sin(a0 + direction * j * math.radians(5.0)), f[2]])
                for j in range(1, 10)
            ]  # fmt: skip
            # Check the whole step before flying any of it.
            prev = np.array(follower.ned(origin))
            for w in wps:
                why = shield.violation(tuple(w), tuple(prev))
                if why is not None:
                    raise SafetyError(f"orbit step {k + 1}: {why}")
                prev = w
            deadline = time.monotonic() + step_timeout_s
            i = 0
            while True:
                if stop.is_set():
                    raise KeyboardInterrupt
                cur = np.array(follower.ned(origin))
                while i < len(wps) - 1 and np.linalg.norm(cur - wps[i]) < max(tolerance_m, 2.0):
                    i += 1
                s = follower.state()
                speed = math.sqrt(s.vn_m_s**2 + s.ve_m_s**2 + s.vd_m_s**2)
                if i == len(wps) - 1 and np.linalg.norm(cur - wps[-1]) < tolerance_m and speed < 0.5:
                    break
                if time.monotonic() > deadline:
                    raise FlightError(f"orbit step {k + 1} not completed within {step_timeout_s:g} s")
                if s.custom_mode != CopterMode.GUIDED:
                    raise FlightError(f"the follower left GUIDED (now {s.mode_name})")
                send_checked(follower, shield, events, "follower_target", wps[i], cur, mode="orbit")
                sent += 1
                follower.wait_update(period)
            events.log(
                "orbit_step", step=k + 1, bearing_deg=math.degrees(a0 + direction * math.pi / 4) % 360.0
            )
        fe_ = np.array(follower.ned(origin)) - np.array(leader.ned(origin))
        result = {
            "run_dir": str(run_dir),
            "direction": "cw" if direction == 1 else "ccw",
            "steps": steps,
            "radius_m": radius,
            "bearing_from_deg": bearing0,
            "bearing_to_deg": math.degrees(math.atan2(fe_[1], fe_[0])) % 360.0,
            "targets_sent": sent,
            "world_checked": world is not None,
            "duration_s": time.time() - t0,
        }
        atomic_write_json(run_dir / "summary.json", result)
        return result
    except KeyboardInterrupt:
        _hold(hub.links[1] if len(hub.links) > 1 else None, events)
        raise
    finally:
        hub.close()
        folder.close()


def _hold(link: VehicleLink | None, events: Any) -> None:
    """Stop the follower where it is (BRAKE), after a stop request during an orbit."""
    if link is None:
        return
    try:
        link.set_mode("BRAKE", timeout_s=3.0)
        events.log("mode", sysid=link.sysid, mode="BRAKE")
    except LfscanError as e:
        events.log("hold_failed", sysid=link.sysid, reason=str(e))


def rtl(
    leader_url: str,
    follower_url: str,
    *,
    run_dir: Path,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
    connect_timeout_s: float = 15.0,
    mode_timeout_s: float = 15.0,
    wait_landed_s: float = 0.0,
    force: bool = False,
    signing_key: bytes | None = None,
) -> dict[str, Any]:
    """Switch both vehicles to RTL (in parallel) and confirm each by the mode its heartbeat reports.

    Each vehicle is first asked for the telemetry this waits on (ArduPilot sends nothing unasked but
    heartbeats): position and landed state. Returns per vehicle the reported mode, whether RTL was
    confirmed (`rtl_confirmed`, else `error` says why) and, with `wait_landed_s` > 0, whether it
    landed and disarmed within that time (`landed`, else `landing_error`); `ok` only when all held.
    """
    for name, v in (("connect timeout", connect_timeout_s), ("mode timeout", mode_timeout_s)):
        if not (math.isfinite(v) and v > 0):
            raise FlightError(f"{name} must be > 0 s, got {v}")
    if not (math.isfinite(wait_landed_s) and wait_landed_s >= 0):
        raise FlightError(f"wait for landing must be >= 0 s, got {wait_landed_s}")
    check_urls(leader_url, follower_url)
    folder = RunFolder(run_dir, force=force).open()
    assert folder.tlog is not None and folder.events is not None
    events = folder.events
    hub = LinkHub(folder.tlog, events, signing_key=signing_key)
    t0 = time.time()
    try:
        links: dict[str, VehicleLink] = {}
        errors: dict[str, str] = {}
        got = hub.connect_all(
            [(leader_url, "leader", leader_sysid), (follower_url, "follower", follower_sysid)],
            timeout_s=connect_timeout_s,
        )
        for role, g in zip(("leader", "follower"), got, strict=True):
            if isinstance(g, BaseException):
                errors[role] = str(g)
            else:
                links[role] = g
        out: dict[str, Any] = {}
        confirmed: dict[str, bool] = {}
        landing_errors: dict[str, str] = {}

        def one(role: str, link: VehicleLink) -> None:
            try:
                link.wait_until(lambda s: s.t_heartbeat_unix_s > 0, 5.0, "heartbeat")
                try:
                    link.request_streams(RTL_STREAM_HZ)
                except LinkError as e:
                    events.log("streams_refused", sysid=link.sysid, role=role, reason=str(e))
                # set_mode returns only once the vehicle's heartbeat reports the mode.
                link.set_mode("RTL", timeout_s=mode_timeout_s)
                confirmed[role] = True
                events.log("mode", sysid=link.sysid, role=role, mode="RTL")
            except (LfscanError, WaitCancelled) as e:
                errors[role] = str(e)

        threads = [threading.Thread(target=one, args=(r, lk), daemon=True) for r, lk in links.items()]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if wait_landed_s > 0:
            for role, link in links.items():
                if role in errors:
                    continue
                try:
                    link.wait_until(lambda s: s.on_ground and not s.armed, wait_landed_s, "landing")
                except FlightError:
                    st = link.state()
                    landing_errors[role] = (
                        f"RTL confirmed, but not landed and disarmed within {wait_landed_s:g} s "
                        f"(mode {st.mode_name}, {'armed' if st.armed else 'disarmed'}, "
                        f"{st.rel_alt_m:.1f} m above home)"
                    )
        for role in ("leader", "follower"):
            got = links.get(role)
            s = got.state() if got is not None else None
            out[role] = {
                "sysid": got.sysid if got is not None else None,
                "mode": s.mode_name if s is not None else None,
                "rtl_confirmed": confirmed.get(role, False),
                "landed": bool(s is not None and s.on_ground and not s.armed),
                "error": errors.get(role),
                "landing_error": landing_errors.get(role),
            }
        hub.close()
        # Neither vehicle answered: nothing was flown or recorded, so no run folder is left behind.
        discard = not folder.used
        result = {
            "run_dir": None if discard else str(run_dir),
            "ok": all(
                out[r]["rtl_confirmed"] and out[r]["error"] is None and out[r]["landing_error"] is None
                for r in out
            ),
            "waited_landed_s": wait_landed_s,
            "links": hub.relay_stats(),
            **out,
            "duration_s": time.time() - t0,
        }
        if not discard:
            atomic_write_json(run_dir / "summary.json", result)
        return result
    finally:
        hub.close()
        folder.close()
