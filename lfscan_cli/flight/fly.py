"""Set up a flight: run folder, logs, links, optional simulator, mission; tear everything down after.

`fly(request)` is the entry point (a `FlyRequest` or a resolved `FlyPlan`, see request.py): it flies
running vehicles with `fly_vehicles()` (real, SITL, or any MAVLink endpoint), or starts simulated
ones with `fly_sitl()`: the embedded simulator with the pair placed in the world (the leader on a
launch column, the follower at its formation position), or two real ArduPilot SITL instances with
`binary` - flown with exactly the same code.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import FlightError, LfscanError
from lfscan_cli.flight.config import SITL_SIM_DEFAULTS, FlightConfig
from lfscan_cli.flight.launch import LaunchPlan, choose_launch, env_config_for_world
from lfscan_cli.flight.link import LinkHub, PairLinks
from lfscan_cli.flight.mission import FlightResult, Mission
from lfscan_cli.flight.relay import check_urls
from lfscan_cli.flight.request import FlightInputs, FlyPlan, FlyRequest, default_run_dir
from lfscan_cli.flight.run_folder import RunFolder
from lfscan_cli.flight.safety import SafetyConfig, Shield
from lfscan_cli.world import World, formation_offset_vox

__all__ = [
    "SITL_SIM_DEFAULTS",
    "FlightInputs",
    "default_run_dir",
    "fly",
    "fly_sitl",
    "fly_vehicles",
    "sim_placement",
    "truth_landed_at_launch",
]

Progress = Callable[[int, int, str], None]
OnEvent = Callable[[dict], None]


def fly(
    request: FlyRequest | FlyPlan,
    *,
    stop: threading.Event | None = None,
    progress: Progress | None = None,
    on_event: OnEvent | None = None,
    step_hook: Callable[[int, Mission], None] | None = None,
    sim_hook: Callable[[Any], None] | None = None,
) -> FlightResult:
    """Fly what `request` says (validated and resolved first when it is a FlyRequest)."""
    plan = request.resolve() if isinstance(request, FlyRequest) else request
    r = plan.request
    common: dict[str, Any] = dict(
        config=plan.config,
        safety=plan.safety,
        stop=stop,
        step_hook=step_hook,
        progress=progress,
        on_event=on_event,
        force=r.force,
        signing_key=plan.signing_key,
        gcs_out=r.gcs_out,
    )
    if r.sitl:
        return fly_sitl(
            plan.inputs,
            plan.run_dir,
            seed=r.seed,
            sim_overrides=plan.sim_overrides,
            binary=str(r.sitl_binary) if r.sitl_binary is not None else None,
            sim_hook=sim_hook,
            **common,
        )
    return fly_vehicles(
        plan.inputs,
        plan.run_dir,
        leader_url=str(r.leader_url),
        follower_url=str(r.follower_url),
        leader_sysid=r.leader_sysid,
        follower_sysid=r.follower_sysid,
        gcs_failsafe="override" if r.no_gcs_failsafe_ok else "require",
        **common,
    )


def fly_vehicles(
    inputs: FlightInputs,
    run: RunFolder | Path,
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
    progress: Progress | None = None,
    on_event: OnEvent | None = None,
    force: bool = False,
    signing_key: bytes | None = None,
    gcs_out: str | None = None,
    gcs_failsafe: str = "require",
    written_params: dict[str, float] | None = None,
    floor_vox: int = 0,
) -> FlightResult:
    """Connect to both vehicles, fly the mission, return both to launch; always closes the logs.

    `run` is an open RunFolder (the caller closes it) or a path (opened and closed here).
    `signing_key`: sign every frame sent and refuse unsigned ones; `gcs_out`: copy every frame of
    both vehicles to a ground station (`udp:HOST:PORT`, read-only); `gcs_failsafe`: what to do about
    a vehicle's FS_GCS_ENABLE (require / set / override, see Mission); `floor_vox`: voxels below this
    up index are ground for the policy (ArduPilot SITL's flat ground, `Mission.floor_vox`).
    """
    cfg = config or FlightConfig()
    cfg.validate()
    check_urls(leader_url, follower_url)
    own = not isinstance(run, RunFolder)
    folder = RunFolder(run, force=force).open() if own else run  # type: ignore[arg-type]
    assert isinstance(folder, RunFolder) and folder.tlog is not None and folder.events is not None
    events = folder.events
    if on_event is not None and own:
        events.add_listener(on_event)
    hub: LinkHub | None = None
    try:
        hub = LinkHub(folder.tlog, events, signing_key=signing_key, gcs_out=gcs_out)
        if gcs_out is not None:
            events.log("gcs_out", to=gcs_out)
        links = []
        for role, url, sid in (
            ("leader", leader_url, leader_sysid),
            ("follower", follower_url, follower_sysid),
        ):
            events.log("connecting", role=role, url=url, sysid=sid)
            links.append(hub.connect(url, name=role, sysid=sid, timeout_s=cfg.connect_timeout_s))
        leader, follower = links
        if leader.sysid == follower.sysid:
            raise FlightError(
                f"leader and follower both report system id {leader.sysid}: give each vehicle its own "
                "MAV_SYSID (SYSID_THISMAV before ArduPilot 4.7)"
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
            folder.path,
            events,
            config=cfg,
            safety=safety,
            stop=stop,
            launch=launch,
            info=info,
            step_hook=step_hook,
            progress=progress,
            log_guard=folder.guard,
            gcs_failsafe=gcs_failsafe,
            written_params=written_params,
        )
        mission.floor_vox = int(floor_vox)
        if inputs.measured is not None:  # a campaign's next sortie starts from the map so far
            mission.measured = np.array(inputs.measured, dtype=bool, copy=True)
            mission.measured_before = mission.measured.copy()
        carried = carry_campaign_beams(inputs, folder.path)
        if inputs.gas is None and carried is None:
            return mission.run()
        from lfscan_cli.flight.report import write_summary

        gas_summary: dict[str, Any] = {"beams": 0}
        if inputs.gas is None:
            result = mission.run()
        else:
            from lfscan_cli.flight.report import gas_config_digest, plume_record
            from lfscan_cli.gas.recorder import GasRecorder

            # fly --gas: beams.csv as it flies; each sortie of a campaign draws its own sensor noise
            sortie = int(inputs.info.get("campaign_sortie") or 1)
            recorder = GasRecorder(inputs.gas, inputs.world, folder.path, noise_stream=sortie - 1)
            live = live_gas_features(mission, inputs, recorder.path, carried)
            if mission.gas_live is not None:  # a failed recorder ends the flight (RTL), not blind features
                mission.gas_live.feed_error = lambda: recorder.error
            recorder.start(lambda: (leader.state(), follower.state()))
            try:
                result = mission.run()
            finally:
                gas_summary = recorder.stop()
            gas_summary["plume"] = inputs.info.get("gas")
            if live is not None:
                gas_summary["live_features"] = live
            gas_summary["plume_digest"] = gas_config_digest(inputs.gas)  # the plume and sensor only
            gas_summary["plume_config"] = plume_record(inputs.gas)  # what --continue compares
        if carried is not None:
            gas_summary.update(carried)
            gas_summary["campaign_beams"] = carried["beams_carried"] + int(gas_summary.get("beams") or 0)
        result.summary["gas"] = gas_summary
        write_summary(folder.path, result.summary)
        return result
    finally:
        if hub is not None:
            hub.close()
        if own:
            folder.close()


def live_gas_features(
    mission: Mission, inputs: FlightInputs, beams_path: Path, carried: dict[str, Any] | None
) -> dict[str, Any] | None:
    """A gas-observing policy's features from this flight's beams.csv (gas/live.py), set on the
    mission; returns the summary's record of how they are made, or None when the policy needs none.

    The wind is the `--gas` plume's `[gas.wind]` (the operator's met station); a campaign's carried
    beams feed the block map and the largest excess (not the last beam: that is this sortie's)."""
    from lfscan_cli.env.observation import gas_obs_size
    from lfscan_cli.gas.live import NOISE_GATE_SIGMA, LiveGasFeatures

    if inputs.gas is None or gas_obs_size(mission.env_config) == 0:
        return None
    n_carried = int(carried["beams_carried"]) if carried is not None else 0
    live = LiveGasFeatures(
        beams_path,
        inputs.world,
        mission.env_config,
        inputs.gas.wind,
        carried=n_carried,
        sensor=inputs.gas.sensor,
    )
    mission.gas_live = live
    return {
        "features": gas_obs_size(mission.env_config),
        "background_ppm": live.background_ppm,
        "wind_from_deg": float(inputs.gas.wind.from_deg),
        "wind_speed_mps": live.speed_mps,
        "blocks": list(live.blocks),
        "carried_beams_in_map": n_carried,
        "per_decision": "beams written since the previous decision (events.jsonl gas_features)",
        "step_beam": "mean of the step's beams in the decision's voxels (else the newest)",
        "noise_gate_sigma": NOISE_GATE_SIGMA,
    }


def carry_campaign_beams(inputs: FlightInputs, run_dir: Path) -> dict[str, Any] | None:
    """`fly --continue RUN` with beams: RUN's beams (its campaign's so far) start this run's beams.csv.

    Returns the summary's record of it (how many, from where, the plume they came from), or None when
    there are none. This sortie's beams (`--gas`) are appended after them, so `lfscan gas reconstruct
    RUN` on the campaign's last run uses every beam of the campaign.
    """
    from lfscan_cli.flight.report import carry_beams

    if inputs.campaign_beams is None:
        return None
    try:
        n = carry_beams(inputs.campaign_beams, run_dir)
    except LfscanError as e:
        raise FlightError(f"cannot carry the campaign's beams into {run_dir}: {e}") from None
    prev = inputs.info.get("continues") or {}
    out = {"beams_carried": n, "carried_from": str(Path(str(prev.get("run_dir", ""))) / "beams.csv")}
    # The station's record of the campaign so far goes on too (this sortie's readings are appended).
    wind = Path(str(prev.get("run_dir", ""))) / "wind.csv"
    if n and prev.get("run_dir") and wind.is_file():
        import shutil

        try:
            shutil.copyfile(wind, run_dir / "wind.csv")
        except OSError as e:
            raise FlightError(
                f"cannot carry the campaign's wind record into {run_dir}: {e.strerror or e}"
            ) from None
        out["wind_carried_from"] = str(wind)
    return out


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
    progress: Progress | None = None,
    on_event: OnEvent | None = None,
    force: bool = False,
    signing_key: bytes | None = None,
    gcs_out: str | None = None,
) -> FlightResult:
    """Start two simulated copters placed in `inputs.world` and fly them (see the module docstring).

    Simulated vehicles get their GCS failsafe switched on (FS_GCS_ENABLE 1: RTL when lfscan's
    heartbeats stop); with `signing_key` they are set up to sign and to require signed commands.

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
    sim_cfg = None
    fields: dict[str, Any] = {}
    claimed: int | None = None
    if binary is None:
        fields = {**SITL_SIM_DEFAULTS, **(sim_overrides or {})}
        if "udp_port_base" not in fields and fields.get("transport", "udp") == "udp":
            # Two free UDP ports from 14540 up, so that flights (and `lfscan sim`) can run side by side.
            fields["udp_port_base"] = claimed = free_udp_base(14540, 2)
        fields.update(sim_placement(world, launch, int(env_cfg.spacing_vox)))
        fields.setdefault("logs_dir", str(run_dir / "sim-logs"))
        fields["vehicles"] = 2
        fields.setdefault("fs_gcs_enable", 1)
        sim_cfg = from_dict(SimConfig, {k: v for k, v in fields.items() if k != "world"}, where="sim")
        sim_cfg.world = world
        sim_cfg.signing_key = signing_key
    try:
        with RunFolder(run_dir, force=force) as folder:
            assert folder.events is not None
            if on_event is not None:
                folder.events.add_listener(on_event)
            flown = dict(
                config=cfg,
                safety=safety,
                stop=stop,
                launch=launch,
                step_hook=step_hook,
                progress=progress,
                signing_key=signing_key,
                gcs_out=gcs_out,
                gcs_failsafe="set",
            )
            if binary is not None:
                from lfscan_cli.flight.sitl import ArduCopterPair

                folder.events.log("sitl_starting", binary=str(binary), vehicles=2)
                with ArduCopterPair(
                    binary, world, launch, int(env_cfg.spacing_vox), run_dir / "sitl"
                ) as pair:
                    from lfscan_cli.flight.sitl import floor_vox, sitl_safety

                    flown["safety"] = sitl_safety(safety, pair.ground_up_m(), world.voxel_m)
                    flown["floor_vox"] = floor_vox(flown["safety"].min_up_m, world.voxel_m)
                    folder.events.log(
                        "sitl_floor",
                        ground_up_m=pair.ground_up_m(),
                        min_up_m=flown["safety"].min_up_m,
                        floor_vox=flown["floor_vox"],
                        why="ArduPilot SITL's ground is flat at the home altitude: no target below it",
                    )
                    urls = pair.connection_urls()
                    info["sitl_instances"] = list(pair.instances or ())
                    if signing_key is not None:
                        from lfscan_cli.flight.signing import setup_signing

                        for k, url in enumerate(urls, start=1):
                            folder.events.log("signing_setup", url=url, sysid=k)
                            setup_signing(url, signing_key, sysid=k, timeout_s=cfg.connect_timeout_s)
                    return fly_vehicles(
                        dataclasses.replace(inputs, info=info),
                        folder,
                        leader_url=urls[0],
                        follower_url=urls[1],
                        leader_sysid=1,
                        follower_sysid=2,
                        written_params=dict(pair.vehicles[0].params),
                        **flown,  # type: ignore[arg-type]
                    )
            from lfscan_cli.sim.simulator import Simulator

            try:
                sim = Simulator(sim_cfg, on_event=sim_event_logger(folder.events))
                sim.start()
            except LfscanError:
                raise
            except OSError as e:
                raise FlightError(f"cannot start the embedded simulator: {e.strerror or e}") from None
            try:
                if sim_hook is not None:
                    sim_hook(sim)
                urls = sim.connection_urls()
                info["sim"] = {
                    k: v
                    for k, v in fields.items()
                    if k not in ("offsets_m",) and not isinstance(v, list | tuple | dict)
                }
                return fly_vehicles(
                    dataclasses.replace(inputs, info=info),
                    folder,
                    leader_url=urls[0],
                    follower_url=urls[1],
                    leader_sysid=1,
                    follower_sysid=2,
                    **flown,  # type: ignore[arg-type]
                )
            finally:
                sim.stop()
    finally:
        if claimed is not None:
            release_udp_ports(claimed, 2)


def sim_event_logger(events: Any) -> Callable[[dict[str, Any]], None]:
    """The embedded simulator's own events (`sim_clock_slow` when it falls behind real time, and
    `sim_clock_ok`) into the run's events.jsonl, where the CLI shows them as warnings."""

    def log(ev: dict[str, Any]) -> None:
        fields = {k: v for k, v in ev.items() if k not in ("event", "time_unix_s")}
        events.log(str(ev.get("event")), t_unix_s=ev.get("time_unix_s"), **fields)

    return log


_UDP_CLAIMS: dict[int, list[Any]] = {}
"""Port -> the open lock file that claims it for this process (see `free_udp_base`)."""


def free_udp_base(start: int, count: int) -> int:
    """The first port P >= `start` with P .. P + count - 1 free for UDP on every address, claimed.

    Free is not enough when two flights start at once: both would see the same ports free and the
    second link's bind fails. So each port is also claimed with an exclusive lock on a file
    (`lfscan-udp-PORT.lock` in the temp folder) that this process holds until `release_udp_ports`
    (or its exit): another lfscan skips claimed ports.
    """
    import fcntl
    import socket
    import tempfile

    for base in range(start, 65535 - count):
        socks, locks = [], []
        ok = False
        try:
            for k in range(count):
                port = base + k
                if port in _UDP_CLAIMS:
                    raise OSError("claimed by this process")
                f = open(Path(tempfile.gettempdir()) / f"lfscan-udp-{port}.lock", "a")  # noqa: SIM115
                locks.append(f)
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # OSError when another process holds it
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("0.0.0.0", port))
            ok = True
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
            if not ok:
                for f in locks:
                    f.close()
        for k, f in enumerate(locks):
            _UDP_CLAIMS[base + k] = [f]
        return base
    raise FlightError(f"no {count} free UDP ports from {start} up")


def release_udp_ports(base: int, count: int) -> None:
    """Give up this process's claim on ports `base` .. `base + count - 1` (from `free_udp_base`)."""
    for port in range(base, base + count):
        for f in _UDP_CLAIMS.pop(port, []):
            f.close()


def truth_landed_at_launch(sim: Any, sysid: int, tol_m: float = 2.0) -> tuple[bool, float]:
    """(landed, disarmed and within `tol_m` of its home; the horizontal distance) from the simulator's truth."""
    tr = sim.vehicle(sysid)
    dist = math.hypot(tr.north_m - tr.home_north_m, tr.east_m - tr.home_east_m)
    return bool(tr.landed and not tr.armed and dist <= tol_m), float(dist)
