"""Set up a flight: run folder, logs, links, optional simulator, mission; tear everything down after.

`fly()` flies vehicles that are already running (real, SITL, or the embedded simulator started by
`fly_sitl()`). `fly_sitl()` starts the embedded simulator with the pair placed in the world (the
leader on a launch column, the follower at its formation position), or two real ArduPilot SITL
instances with `binary`, and flies them with exactly the same code.
"""

from __future__ import annotations

import math
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lfscan_cli.errors import FlightError, LfscanError
from lfscan_cli.flight.link import LinkHub, PairLinks
from lfscan_cli.flight.mission import (
    FlightConfig,
    FlightResult,
    LaunchPlan,
    Mission,
    choose_launch,
    env_config_for_world,
)
from lfscan_cli.flight.relay import check_urls
from lfscan_cli.flight.runlog import discard_unused_run, open_run_folder
from lfscan_cli.flight.safety import SafetyConfig, Shield
from lfscan_cli.world import World, formation_offset_vox

# Embedded-simulator settings for `lfscan fly --sitl` (faster than ArduCopter's defaults so that a
# whole mission fits in about three minutes); a [sim] table in --config overrides any of them.
SITL_SIM_DEFAULTS: dict[str, Any] = {
    "speed_m_s": 6.0,
    "speed_up_m_s": 3.0,
    "speed_down_m_s": 3.0,
    "accel_m_s2": 4.0,
    "accel_z_m_s2": 2.5,
    "land_speed_m_s": 1.0,
    "land_alt_low_m": 4.0,
    "rtl_loiter_s": 1.0,
    "land_disarm_s": 1.0,
    "gps_warmup_s": 2.0,
}


def default_run_dir(root: str | Path = "runs") -> Path:
    """runs/fly-YYYYmmdd-HHMMSS (with a -N suffix when taken)."""
    base = Path(root) / time.strftime("fly-%Y%m%d-%H%M%S")
    p, k = base, 1
    while p.exists():
        k += 1
        p = Path(f"{base}-{k}")
    return p


@dataclass
class FlightInputs:
    """What to fly: the world, the policy and the environment config it was trained with."""

    world: World
    env_config: Any
    policy: Any
    info: dict[str, Any] = field(default_factory=dict)
    """Recorded in summary.json (policy, world source, seed, ...)."""


def fly(
    inputs: FlightInputs,
    run_dir: Path,
    *,
    leader_url: str,
    follower_url: str,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
    config: FlightConfig | None = None,
    safety: SafetyConfig | None = None,
    stop: threading.Event | None = None,
    launch: LaunchPlan | None = None,
    step_hook: Callable[[int, Mission], None] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    on_event: Callable[[dict], None] | None = None,
) -> FlightResult:
    """Connect to both vehicles, fly the mission, return both to launch; always closes the logs."""
    cfg = config or FlightConfig()
    cfg.validate()
    check_urls(leader_url, follower_url)
    tlog, events, created = open_run_folder(run_dir)
    if on_event is not None:
        events.add_listener(on_event)
    hub: LinkHub | None = None
    failed = True
    try:
        hub = LinkHub(tlog, events)
        leader = hub.connect(leader_url, name="leader", sysid=leader_sysid, timeout_s=cfg.connect_timeout_s)
        follower = hub.connect(
            follower_url, name="follower", sysid=follower_sysid, timeout_s=cfg.connect_timeout_s
        )
        if leader.sysid == follower.sysid:
            raise FlightError(
                f"leader and follower both report system id {leader.sysid}: give each vehicle its own SYSID_THISMAV"
            )
        events.log(
            "connected",
            leader_sysid=leader.sysid,
            follower_sysid=follower.sysid,
            leader_url=leader_url,
            follower_url=follower_url,
        )
        info = {
            **inputs.info,
            "leader": {"url": leader_url, "sysid": leader.sysid},
            "follower": {"url": follower_url, "sysid": follower.sysid},
        }
        mission = Mission(
            PairLinks(hub, leader, follower),
            inputs.world,
            inputs.env_config,
            inputs.policy,
            Path(run_dir),
            events,
            config=cfg,
            safety=safety,
            stop=stop,
            launch=launch,
            info=info,
            step_hook=step_hook,
            progress=progress,
        )
        result = mission.run()
        failed = False
        return result
    finally:
        if hub is not None:
            hub.close()
        if failed:
            # A start that never heard a vehicle leaves no empty run folder behind.
            discard_unused_run(tlog, events, created)
        events.close()
        tlog.close()


def sim_placement(world: World, launch: LaunchPlan, spacing_vox: int) -> dict[str, Any]:
    """SimConfig fields that put vehicle 1 on the leader's launch column and vehicle 2 at the formation."""
    import pymap3d

    v = world.voxel_m
    n = (launch.leader_vox[0] + 0.5) * v
    e = (launch.leader_vox[1] + 0.5) * v
    lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *world.origin_lla)
    dn, de = (int(x) for x in formation_offset_vox(launch.bearing_idx, spacing_vox))
    return {
        "home_lat_deg": float(lat),
        "home_lon_deg": float(lon),
        "offsets_m": ((0.0, 0.0), (dn * v, de * v)),
    }


def fly_sitl(
    inputs: FlightInputs,
    run_dir: Path,
    *,
    seed: int = 0,
    sim_overrides: dict[str, Any] | None = None,
    binary: str | None = None,
    config: FlightConfig | None = None,
    safety: SafetyConfig | None = None,
    stop: threading.Event | None = None,
    step_hook: Callable[[int, Mission], None] | None = None,
    sim_hook: Callable[[Any], None] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    on_event: Callable[[dict], None] | None = None,
) -> FlightResult:
    """Start two simulated copters placed in `inputs.world` and fly them (see the module docstring).

    `sim_hook(simulator)` is called once the embedded simulator runs (tests inject faults with it).
    """
    from lfscan_cli.config import from_dict
    from lfscan_cli.sim.config import SimConfig

    cfg = config or FlightConfig()
    cfg.validate()
    world = inputs.world
    env_cfg = env_config_for_world(inputs.env_config, world)
    shield = Shield(world, safety or SafetyConfig())
    launch = choose_launch(world, int(env_cfg.spacing_vox), seed, shield, cfg.start_agl_vox)
    run_dir = Path(run_dir)
    info = {
        **inputs.info,
        "sitl": "arducopter" if binary else "embedded",
        "launch_vox": launch.leader_vox.tolist(),
    }
    if binary is not None:
        from lfscan_cli.flight.sitl import ArduCopterPair

        with ArduCopterPair(binary, world, launch, int(env_cfg.spacing_vox), run_dir / "sitl") as pair:
            urls = pair.connection_urls()
            return fly(
                FlightInputs(world, inputs.env_config, inputs.policy, info),
                run_dir,
                leader_url=urls[0],
                follower_url=urls[1],
                leader_sysid=1,
                follower_sysid=2,
                config=cfg,
                safety=safety,
                stop=stop,
                launch=launch,
                step_hook=step_hook,
                progress=progress,
                on_event=on_event,
            )
    from lfscan_cli.sim.simulator import Simulator

    fields = dict(SITL_SIM_DEFAULTS)
    fields.update(sim_overrides or {})
    fields.update(sim_placement(world, launch, int(env_cfg.spacing_vox)))
    fields.setdefault("logs_dir", str(run_dir / "sim-logs"))
    fields["vehicles"] = 2
    world_obj = world
    sim_cfg = from_dict(SimConfig, {k: v for k, v in fields.items() if k != "world"}, where="sim")
    sim_cfg.world = world_obj
    if run_dir.exists() and not run_dir.is_dir():
        raise FlightError(f"{run_dir} exists and is not a folder; choose another --out")
    if (run_dir / "flight.tlog").exists():
        raise FlightError(f"{run_dir} already holds a flight (flight.tlog); choose another --out")
    created = []
    p = run_dir
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        sim = Simulator(sim_cfg)
        sim.start()
    except LfscanError:
        _discard_sim_run(run_dir, created)
        raise
    except OSError as e:
        _discard_sim_run(run_dir, created)
        raise FlightError(f"cannot start the embedded simulator: {e.strerror or e}") from None
    flown = False
    try:
        if sim_hook is not None:
            sim_hook(sim)
        urls = sim.connection_urls()
        info["sim"] = {
            k: v
            for k, v in fields.items()
            if k not in ("offsets_m",) and not isinstance(v, list | tuple | dict)
        }
        result = fly(
            FlightInputs(world, inputs.env_config, inputs.policy, info),
            run_dir,
            leader_url=urls[0],
            follower_url=urls[1],
            leader_sysid=1,
            follower_sysid=2,
            config=cfg,
            safety=safety,
            stop=stop,
            launch=launch,
            step_hook=step_hook,
            progress=progress,
            on_event=on_event,
        )
        flown = True
        return result
    finally:
        sim.stop()
        if not flown and not (run_dir / "flight.tlog").exists():
            _discard_sim_run(run_dir, created)


def _discard_sim_run(run_dir: Path, created: list[Path]) -> None:
    """No flight happened (no tlog): drop the simulator's logs and the folders this run created."""
    shutil.rmtree(run_dir / "sim-logs", ignore_errors=True)
    for d in created:  # innermost first; a folder holding anything else stays
        try:
            d.rmdir()
        except OSError:
            return


def truth_landed_at_launch(sim: Any, sysid: int, tol_m: float = 2.0) -> tuple[bool, float]:
    """(landed, disarmed and within `tol_m` of its home; the horizontal distance) from the simulator's truth."""
    tr = sim.vehicle(sysid)
    dist = math.hypot(tr.north_m - tr.home_north_m, tr.east_m - tr.home_east_m)
    return bool(tr.landed and not tr.armed and dist <= tol_m), float(dist)


__all__ = ["FlightInputs", "default_run_dir", "fly", "fly_sitl", "sim_placement", "truth_landed_at_launch"]
