"""Several leader-follower pairs in one flight: 2K vehicles, one mission loop per pair, one shared map.

Pair p (from 1) is the leader with system id 2p-1 and the follower 2p (DESIGN.md). Each pair flies
its own `Mission` (its own thread, policy copy, follower loop and launch in its north strip, the
env's `strip_bounds`), all pairs write one measured map and one run folder (one flight.tlog and
events.jsonl for all vehicles; each pair's coverage.npz and summary.json in `pair-P/`; the
swarm's coverage.npz and summary.json at the top).

Separation: every pair's shield is a `SwarmShield`, which refuses any target (leader steps,
follower loop, holds, repositions) closer than `separation_m` to the position of a vehicle of
another pair or to the last target sent to it, and masks the policy actions whose end voxels
would do that. Every way out returns all 2K vehicles: the return altitudes are staggered over all
of them (vehicle i of 2K at one stagger above vehicle i-1), and a pair that ends on an error or
Ctrl-C stops the others, which then return too. A pair that finishes normally (return action,
budget, step limit) returns alone while the others go on.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import FlightError, LfscanError, SafetyError
from lfscan_cli.flight.config import SITL_SIM_DEFAULTS, FlightConfig
from lfscan_cli.flight.launch import LaunchPlan, choose_launch, env_config_for_world
from lfscan_cli.flight.link import LinkHub, PairLinks, VehicleLink
from lfscan_cli.flight.mission import Mission
from lfscan_cli.flight.request import FlightInputs
from lfscan_cli.flight.run_folder import RunFolder
from lfscan_cli.flight.safety import SafetyConfig, Shield
from lfscan_cli.world import World, formation_offset_vox

MAX_PAIRS = 8
"""Pairs one flight takes (16 vehicles: the embedded simulator stays near real time)."""


def pair_sysids(pair: int) -> tuple[int, int]:
    """(leader, follower) system ids of pair `pair` (from 1)."""
    return 2 * pair - 1, 2 * pair


class Separation:
    """Where every vehicle is and was last sent (thread-safe): what the swarm shields check against."""

    def __init__(self, world: World, separation_m: float) -> None:
        self.world = world
        self.separation_m = float(separation_m)
        self.links: dict[int, VehicleLink] = {}
        self.targets: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()

    def _position(self, link: VehicleLink) -> np.ndarray | None:
        s = link.state()
        if not s.has_position:
            return None
        n, e, d = self.world.lla_to_ned(s.lat_deg, s.lon_deg, s.alt_m)
        return np.array([float(n), float(e), float(d)])

    def too_close(self, target_ned: np.ndarray, exclude: tuple[int, ...]) -> str | None:
        """Why `target_ned` is closer than the separation to another vehicle, or None."""
        t = np.asarray(target_ned, dtype=np.float64)
        with self._lock:
            links = dict(self.links)
            targets = dict(self.targets)
        for sysid in sorted(set(links) | set(targets)):
            if sysid in exclude:
                continue
            link = links.get(sysid)
            here = self._position(link) if link is not None else None
            for what, p in (("position", here), ("target", targets.get(sysid))):
                if p is None:
                    continue
                d = float(np.linalg.norm(t - p))
                if d < self.separation_m:
                    return (
                        f"target is {d:.1f} m from system {sysid}'s {what} "
                        f"(separation {self.separation_m:g} m between pairs)"
                    )
        return None

    def note(self, sysid: int, target_ned: np.ndarray) -> None:
        with self._lock:
            self.targets[int(sysid)] = np.asarray(target_ned, dtype=np.float64).copy()


class SwarmShield:
    """A pair's Shield plus the separation from the other pairs (the Shield's interface, delegated)."""

    def __init__(self, base: Shield, separation: Separation, own_sysids: tuple[int, int]) -> None:
        self.base = base
        self.separation = separation
        self.own = tuple(int(s) for s in own_sysids)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    def check(self, sysid, target_ned, current_ned, vel_ned_m_s=None):
        why = self.separation.too_close(np.asarray(target_ned, dtype=np.float64), self.own)
        if why is not None:
            self.base.checked += 1
            self.base.refused += 1
            raise SafetyError(f"system {sysid}: {why}")
        ct = self.base.check(sysid, target_ned, current_ned, vel_ned_m_s)
        self.separation.note(sysid, np.array([ct.north_m, ct.east_m, ct.down_m]))
        return ct

    def action_mask(self, leader_vox, follower_vox, bearing_idx: int, spacing_vox: int) -> np.ndarray:
        """The world's mask, less the actions whose end voxels come too close to another pair."""
        mask = self.base.action_mask(leader_vox, follower_vox, bearing_idx, spacing_vox)
        w = self.base.world
        for a in np.flatnonzero(mask):
            lp, fp, _ = self.base.action_targets(leader_vox, follower_vox, bearing_idx, spacing_vox, int(a))
            for v in (lp[-1], fp[-1]):
                n, e, d = w.voxel_center_ned(np.asarray(v))
                if self.separation.too_close(np.array([float(n), float(e), float(d)]), self.own):
                    mask[a] = False
                    break
        from lfscan_cli.env.actions import RETURN

        mask[RETURN] = True
        return mask


def choose_pair_launches(
    world: World,
    pairs: int,
    spacing_vox: int,
    separation_vox: int,
    seed: int,
    safety: SafetyConfig,
    agl_vox: int,
) -> list[LaunchPlan]:
    """One launch per pair, each inside its north strip (`strip_bounds`), picked as `choose_launch` does."""
    from lfscan_cli.env.swarm import strip_bounds

    out = []
    for p in range(pairs):
        lo, hi = strip_bounds(world.shape[0], pairs, p, separation_vox)
        occ = world.occupied.copy()
        occ[:lo] = True
        occ[hi:] = True
        strip = World(occupied=occ, voxel_m=world.voxel_m, origin_lla=world.origin_lla)
        shield = Shield(strip, safety)
        for attempt in range(64):
            try:
                lp = choose_launch(strip, spacing_vox, seed + p + 1000 * attempt, shield, agl_vox)
            except SafetyError:
                raise SafetyError(
                    f"pair {p + 1} of {pairs} has no launch spot in its north strip {lo}..{hi - 1}: fewer "
                    "pairs or a larger world"
                ) from None
            # A vehicle stands on its column's terrain: nothing (a tree crown) may hang over it.
            if _climb_clear(world, lp.leader_vox) and _climb_clear(world, lp.follower_vox):
                break
        else:
            raise SafetyError(f"pair {p + 1} of {pairs}: no launch column free from the ground up")
        out.append(lp)
    return out


def _climb_clear(world: World, vox: np.ndarray) -> bool:
    """The column of `vox` is free from its terrain top (first free voxel from the floor) up to `vox`."""
    col = world.occupied[int(vox[0]), int(vox[1])]
    first_free = int(np.argmax(~col)) if (~col).any() else len(col)
    return not bool(col[first_free : int(vox[2]) + 1].any())


def _sim_fields(world: World, launches: list[LaunchPlan], spacing_vox: int) -> dict[str, Any]:
    """SimConfig fields: home on pair 1's leader column; every vehicle offset to its own column."""
    import pymap3d

    v = world.voxel_m
    ref = launches[0].leader_vox
    lat, lon, _ = pymap3d.ned2geodetic((ref[0] + 0.5) * v, (ref[1] + 0.5) * v, 0.0, *world.origin_lla)
    offsets = []
    for lp in launches:
        dn, de = (int(x) for x in formation_offset_vox(lp.bearing_idx, spacing_vox))
        ln, le = (lp.leader_vox[0] - ref[0]) * v, (lp.leader_vox[1] - ref[1]) * v
        offsets += [(float(ln), float(le)), (float(ln + dn * v), float(le + de * v))]
    return {"home_lat_deg": float(lat), "home_lon_deg": float(lon), "offsets_m": tuple(offsets)}


def fly_swarm_sitl(
    inputs: FlightInputs,
    run_dir: Path,
    pairs: int,
    *,
    seed: int = 0,
    sim_overrides: dict[str, Any] | None = None,
    config: FlightConfig | None = None,
    safety: SafetyConfig | None = None,
    stop: threading.Event | None = None,
    force: bool = False,
    sim_hook: Any = None,
    binary: str | None = None,
    on_event: Any = None,
) -> dict[str, Any]:
    """Start 2 * `pairs` copters and fly every pair (module docstring).

    The embedded simulator, or with `binary` 2 * `pairs` ArduPilot `arducopter` SITL instances (free
    instance numbers, system ids 1 .. 2K, each on its launch column). Returns the swarm summary
    (also in run_dir/summary.json); its `exit_code` is the worst pair's. `on_event(event)` gets every
    event logged to events.jsonl (the CLI shows the warnings among them).
    """
    from lfscan_cli.flight.fly import free_udp_base, release_udp_ports

    if not 2 <= pairs <= MAX_PAIRS:
        raise FlightError(f"--pairs must be in 2..{MAX_PAIRS} (one pair: leave --pairs out), got {pairs}")
    cfg = config or FlightConfig()
    cfg.validate()
    safety = safety or SafetyConfig()
    world = inputs.world
    env_cfg = env_config_for_world(inputs.env_config, world)
    spacing = int(env_cfg.spacing_vox)
    launches = choose_pair_launches(
        world, pairs, spacing, int(env_cfg.separation_vox), seed, safety, cfg.start_agl_vox
    )
    stop = stop or threading.Event()
    if binary is not None:
        return _fly_arducopter(
            inputs, Path(run_dir), launches, env_cfg, cfg, safety, stop, seed, binary, force, on_event
        )
    fields = {**SITL_SIM_DEFAULTS, **(sim_overrides or {})}
    claimed: int | None = None
    if "udp_port_base" not in fields and fields.get("transport", "udp") == "udp":
        fields["udp_port_base"] = claimed = free_udp_base(14540, 2 * pairs)
    try:
        return _fly_embedded(inputs, run_dir, fields, world, launches, spacing, env_cfg, cfg, safety, stop, seed,
                             force, sim_hook, on_event)  # fmt: skip
    finally:
        if claimed is not None:
            release_udp_ports(claimed, 2 * pairs)


def _fly_embedded(
    inputs,
    run_dir,
    fields,
    world,
    launches,
    spacing,
    env_cfg,
    cfg,
    safety,
    stop,
    seed,
    force,
    sim_hook,
    on_event,
) -> dict[str, Any]:
    """`fly_swarm_sitl` on the embedded simulator (`fields`: its SimConfig fields so far)."""
    from lfscan_cli.config import from_dict
    from lfscan_cli.flight.fly import sim_event_logger
    from lfscan_cli.sim.config import SimConfig
    from lfscan_cli.sim.simulator import Simulator

    fields.update(_sim_fields(world, launches, spacing))
    fields.setdefault("logs_dir", str(Path(run_dir) / "sim-logs"))
    fields["vehicles"] = 2 * len(launches)
    sim_cfg = from_dict(SimConfig, {k: v for k, v in fields.items() if k != "world"}, where="sim")
    sim_cfg.world = world
    with RunFolder(Path(run_dir), force=force) as folder:
        assert folder.events is not None
        if on_event is not None:
            folder.events.add_listener(on_event)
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
            return _fly_pairs(inputs, folder, urls, launches, env_cfg, cfg, safety, stop, seed)
        finally:
            sim.stop()


def _fly_arducopter(
    inputs, run_dir, launches, env_cfg, cfg, safety, stop, seed, binary, force, on_event=None
) -> dict[str, Any]:
    """2K `arducopter` SITL processes (one per vehicle), flown like the embedded simulator's."""
    import pymap3d

    from lfscan_cli.flight.sitl import SitlProcess, claimed_instances, floor_vox, sitl_safety

    world = inputs.world
    v = world.voxel_m
    top = world.ground_top_vox()
    spacing = int(env_cfg.spacing_vox)
    procs: list[SitlProcess] = []
    homes: list[tuple[int, int]] = []
    with RunFolder(run_dir, force=force) as folder:
        assert folder.events is not None
        if on_event is not None:
            folder.events.add_listener(on_event)
        try:
            with claimed_instances(2 * len(launches)) as instances:
                folder.events.log(
                    "sitl_starting", binary=str(binary), vehicles=2 * len(launches), instances=instances
                )
                for p, lp in enumerate(launches, start=1):
                    dn, de = (int(x) for x in formation_offset_vox(lp.bearing_idx, spacing))
                    cols = (
                        (int(lp.leader_vox[0]), int(lp.leader_vox[1])),
                        (int(lp.leader_vox[0]) + dn, int(lp.leader_vox[1]) + de),
                    )
                    homes.extend(cols)
                    for sid, (n, e) in zip(pair_sysids(p), cols, strict=True):
                        lat, lon, alt = pymap3d.ned2geodetic(
                            (n + 0.5) * v, (e + 0.5) * v, -float(top[n, e]) * v, *world.origin_lla
                        )
                        proc = SitlProcess(
                            binary, run_dir / "sitl" / f"sys{sid}", instance=instances[sid - 1], sysid=sid,
                            home=f"{lat:.7f},{lon:.7f},{alt:.2f},0",
                        )  # fmt: skip
                        proc.start()
                        procs.append(proc)
            for proc in procs:
                proc.check_started()
            urls = [proc.url for proc in procs]
            inputs = dataclasses.replace(inputs, info={**inputs.info, "sitl_instances": instances})
            # ArduPilot SITL's ground is flat at each home's altitude: no target below the highest.
            grounds = [float(top[n, e]) * v for n, e in homes]
            safety = sitl_safety(safety, grounds, v)
            floor = floor_vox(safety.min_up_m, v)
            folder.events.log("sitl_floor", ground_up_m=grounds, min_up_m=safety.min_up_m, floor_vox=floor)
            out = _fly_pairs(
                inputs, folder, urls, launches, env_cfg, cfg, safety, stop, seed, floor_vox=floor
            )
            out["sitl"] = "arducopter"
            return out
        finally:
            for proc in procs:
                proc.stop()


def _fly_pairs(
    inputs, folder, urls, launches, env_cfg, cfg, safety, stop, seed, floor_vox: int = 0
) -> dict[str, Any]:
    from lfscan_cli.flight.report import write_coverage, write_summary
    from lfscan_cli.rl.baselines import LawnmowerPolicy

    world = inputs.world
    pairs = len(launches)
    events = folder.events
    assert events is not None and folder.tlog is not None
    separation_m = float(env_cfg.separation_vox) * world.voxel_m
    sep = Separation(world, separation_m)
    measured = (
        np.zeros(world.shape, dtype=bool) if inputs.measured is None else np.array(inputs.measured, bool)
    )
    from lfscan_cli.flight.fly import carry_campaign_beams

    carried = carry_campaign_beams(inputs, folder.path)  # the campaign's beams stay with its last run
    hub = LinkHub(folder.tlog, events)
    missions: list[Mission] = []
    results: list[Any] = [None] * pairs
    try:
        for p in range(1, pairs + 1):
            for role, sid in zip(("leader", "follower"), pair_sysids(p), strict=True):
                events.log("connecting", role=role, pair=p, url=urls[sid - 1], sysid=sid)
                link = hub.connect(
                    urls[sid - 1], name=f"{role}{p}", sysid=sid, timeout_s=cfg.connect_timeout_s
                )
                sep.links[sid] = link
        for p in range(1, pairs + 1):
            lid, fid = pair_sysids(p)
            policy = copy.deepcopy(inputs.policy)
            if isinstance(policy, LawnmowerPolicy):
                from lfscan_cli.env.swarm import strip_bounds

                policy.n_bounds = np.array(
                    [strip_bounds(world.shape[0], pairs, p - 1, int(env_cfg.separation_vox))]
                )
            pair_dir = folder.path / f"pair-{p}"
            pair_dir.mkdir(exist_ok=True)
            info = {
                **inputs.info,
                "pair": p,
                "pairs": pairs,
                "leader": {"url": urls[lid - 1], "sysid": lid},
                "follower": {"url": urls[fid - 1], "sysid": fid},
                "launch_vox": launches[p - 1].leader_vox.tolist(),
            }
            m = Mission(
                PairLinks(hub, sep.links[lid], sep.links[fid]),
                world,
                inputs.env_config,
                policy,
                pair_dir,
                events,
                config=cfg,
                safety=safety,
                stop=stop,
                launch=launches[p - 1],
                info=info,
                log_guard=folder.guard,
                gcs_failsafe="set",  # simulated vehicles: lfscan switches their GCS failsafe on
            )
            m.measured = measured  # one map for the world
            m.floor_vox = floor_vox  # ArduPilot SITL: its flat ground, for the policy's state
            m.rtl_slot = 2 * (p - 1)
            m.shield = SwarmShield(m.shield, sep, (lid, fid))  # type: ignore[assignment]
            missions.append(m)

        def run(i: int) -> None:
            try:
                results[i] = missions[i].run()
            finally:
                r = results[i]
                if r is None or r.exit_code != 0:
                    stop.set()  # an error or Ctrl-C in one pair brings every pair home

        threads = [
            threading.Thread(target=run, args=(i,), name=f"pair-{i + 1}", daemon=True) for i in range(pairs)
        ]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        hub.close()
    per_pair = [r.summary if r is not None else {"exit_code": 1, "message": "did not run"} for r in results]
    free = max(1, world.free_count)
    coverage = float(np.count_nonzero(measured & ~world.occupied)) / free
    steps = sorted((s for m in missions for s in m.steps), key=lambda s: s["t_unix_s"])
    tracks = {}
    for p, m in enumerate(missions, start=1):
        for role, tr in m.tracks.items():
            tracks[f"{role}{p}"] = (list(tr.link.track), tr.home_ned)
            if p == 1:  # the single-pair keys too, so the single-pair figures still read the run
                tracks[role] = tracks[f"{role}{p}"]
    if missions:
        write_coverage(
            folder.path, world, measured, missions[0].home_vox, steps, tracks,
            measured_before=None if inputs.measured is None else np.asarray(inputs.measured, dtype=bool),
            campaign_sortie=int(inputs.info.get("campaign_sortie") or 1),
        )  # fmt: skip
    codes = {int(s.get("exit_code", 1)) for s in per_pair}
    # An error anywhere is the flight's error (the others were stopped by it: 130); else Ctrl-C; else 0.
    exit_code = 1 if codes - {0, 130} else (130 if 130 in codes else 0)
    landed = all(bool(s.get("landed")) for s in per_pair)
    try:
        sep_stats = min_separation_from_tlog(folder.path / "flight.tlog", pairs)
    except LfscanError as e:
        sep_stats = {"error": str(e)}
    mission_s = [float(s.get("mission_s") or 0.0) for s in per_pair]
    summary = {
        "status": "done",
        "pairs": pairs,
        "vehicles": 2 * pairs,
        "coverage": coverage,
        "steps": sum(int(s.get("steps") or 0) for s in per_pair),
        "landed": landed,
        "exit_code": exit_code,
        "message": "; ".join(f"pair {i + 1}: {s.get('message', '')}" for i, s in enumerate(per_pair)),
        "mission_s": max(mission_s) if mission_s else 0.0,
        "separation_m": separation_m,
        "separation": sep_stats,
        "shield_refused": sum(int((s.get("shield") or {}).get("refused", 0)) for s in per_pair),
        "per_pair": [
            {
                k: s.get(k)
                for k in (
                    "pair",
                    "end_reason",
                    "message",
                    "exit_code",
                    "steps",
                    "landed",
                    "mission_s",
                    "vehicles",
                )
            }
            for s in per_pair
        ],
        **{k: v for k, v in inputs.info.items() if k not in ("pair", "pairs")},
        "sitl": inputs.info.get("sitl", "arducopter" if "sitl_instances" in inputs.info else "embedded"),
        "seed": seed,
    }
    if carried is not None:
        summary["gas"] = {"beams": 0, **carried, "campaign_beams": carried["beams_carried"]}
    write_summary(folder.path, summary)
    return {"run_dir": str(folder.path), **summary}


def min_separation_from_tlog(path: Path, pairs: int, rate_hz: float = 10.0) -> dict[str, Any]:
    """Least distance between two vehicles of different pairs while both flew, from GLOBAL_POSITION_INT.

    Positions (WGS84 -> local ENU of the first vehicle's first fix; samples before a GPS fix, all
    zeros, are dropped) are interpolated on a common `rate_hz` grid over the span two vehicles
    share; a vehicle counts as flying while more than 1 m above its home (`relative_alt`).
    """
    import pymap3d

    from lfscan_cli.logs.tlog import read_tlog

    data = read_tlog(path, types={"GLOBAL_POSITION_INT"})
    series: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    ref = None
    for sid in range(1, 2 * pairs + 1):
        s = data.get(sid, "GLOBAL_POSITION_INT")
        if s is None or len(s["time_unix_s"]) < 2:
            continue
        fix = (s["lat"] != 0) | (s["lon"] != 0)  # ArduPilot sends zeros until its GPS has a fix
        if np.count_nonzero(fix) < 2:
            continue
        lat, lon, alt = s["lat"][fix] * 1e-7, s["lon"][fix] * 1e-7, s["alt"][fix] * 1e-3
        if ref is None:
            ref = (float(lat[0]), float(lon[0]), float(alt[0]))
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *ref)
        t = s["time_unix_s"][fix]
        order = np.argsort(t, kind="stable")
        agl = s["relative_alt"][fix][order] * 1e-3
        series[sid] = (t[order], np.stack([n, e, u, agl], axis=1)[order])
    best = math.inf
    where: dict[str, Any] = {}
    for a in series:
        for b in series:
            if b <= a or (a + 1) // 2 == (b + 1) // 2:
                continue
            ta, pa = series[a]
            tb, pb = series[b]
            t0, t1 = max(ta[0], tb[0]), min(ta[-1], tb[-1])
            if t1 <= t0:
                continue
            grid = np.arange(t0, t1, 1.0 / rate_hz)
            qa = np.stack([np.interp(grid, ta, pa[:, k]) for k in range(4)], axis=1)
            qb = np.stack([np.interp(grid, tb, pb[:, k]) for k in range(4)], axis=1)
            flying = (qa[:, 3] > 1.0) & (qb[:, 3] > 1.0)  # both more than 1 m above their homes
            if not flying.any():
                continue
            d = np.linalg.norm(qa[:, :3] - qb[:, :3], axis=1)[flying]
            i = int(d.argmin())
            if d[i] < best:
                best = float(d[i])
                where = {"sysids": [a, b], "t_unix_s": float(grid[flying][i])}
    return {"min_m": best if math.isfinite(best) else None, **where, "vehicles_seen": sorted(series)}
