"""The policy-in-the-loop mission of a leader-follower pair, with every way out ending at home.

`Mission.run()` flies:

1. Pre-flight: both vehicles heard, telemetry streams set, GPS 3D fix and home known, batteries above
   `battery_start_min_frac`, both homes inside the mission volume's horizontal extent (else
   SafetyError: the world is not where the vehicles are). RTL_ALT is set per vehicle so the two return
   at altitudes one stagger apart, both above every obstacle of the world.
2. Launch: GUIDED (set explicitly, ArduPilot), arm, take off to the start altitude over their own
   launch points (horizontally apart), then move into formation (shield-checked targets).
3. Steps: observation from the world and the voxels measured so far -> policy action -> safety shield
   (action mask; a refused choice is replaced by an allowed one and logged) -> leader target; the
   follower loop keeps formation (or flies the orbit arc); wait until both reach their targets ->
   measure the beam from the actual positions (line of sight checked on the world) -> next step.
4. End by the return action, the step limit, the policy's battery budget, or the real battery reserve.

Whatever ends the flight (normal end, error, link loss beyond `link_timeout_s`, low battery, a stop
request from Ctrl-C, any exception), `run()` puts both vehicles into RTL, waits for both to land and
disarm, and writes the summary. While a link is lost for more than `link_loss_s`, the other vehicle
holds (no new targets); when the link comes back within `link_timeout_s` the mission goes on.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.ardupilot import CopterMode
from lfscan_cli.config import to_dict
from lfscan_cli.env.actions import ACTION_NAMES, NUM_ACTIONS, ORBIT_CCW, ORBIT_CW, RETURN
from lfscan_cli.env.battery import rtl_cost_frac, step_drain_frac
from lfscan_cli.env.tables import make_tables
from lfscan_cli.errors import FlightError, LfscanError, SafetyError
from lfscan_cli.flight.config import FlightConfig
from lfscan_cli.flight.follower import FollowerLoop, MotionLimits
from lfscan_cli.flight.launch import (
    LaunchPlan,
    choose_launch,
    env_config_for_world,
    escape_path,
    launch_from_homes,
    return_altitudes_m,
)
from lfscan_cli.flight.link import PairLinks, VehicleLink, VehicleState, WaitCancelled
from lfscan_cli.flight.preflight import (
    GCS_FAILSAFE_POLICIES,
    check_gcs_failsafe,
    check_param_names,
    wait_ready,
)
from lfscan_cli.flight.report import (
    PAPER_COMMAND_PROPAGATION_MS,
    lag_fields,
    write_coverage,
    write_summary,
)
from lfscan_cli.flight.safety import SafetyConfig, Shield
from lfscan_cli.flight.targets import send_checked
from lfscan_cli.world import World, formation_offset_vox, measured_line

# Kept importable from here (older callers and tests): the config, the launch plan, the lag view.
__all__ = [
    "PAPER_COMMAND_PROPAGATION_MS",
    "FlightConfig",
    "FlightResult",
    "LaunchPlan",
    "Mission",
    "MissionEnd",
    "choose_launch",
    "env_config_for_world",
    "lag_fields",
]


JUNK_WARN_FRAMES = 50
"""Refused frames/datagrams on a link before the flight warns about them (and again in the summary)."""


@dataclass
class MissionEnd(Exception):
    """Raised inside the mission to end it; `exit_code` 0 (normal), 1 (error) or 130 (interrupted)."""

    reason: str
    message: str = ""
    exit_code: int = 0


@dataclass
class FlightResult:
    """What `Mission.run()` returns: the summary (also in summary.json) and the exit code to use."""

    summary: dict[str, Any]
    exit_code: int
    message: str = ""


@dataclass
class _Track:
    """Per-vehicle bookkeeping of the mission thread."""

    link: VehicleLink
    home_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    lost_since: float | None = None
    rtl_alt_m: float = math.nan


class Mission:
    """One flight of the pair (see the module docstring). Build, then call `run()` once."""

    def __init__(
        self,
        links: PairLinks,
        world: World,
        env_config: Any,
        policy: Any,
        run_dir: Path,
        events: Any,
        *,
        config: FlightConfig | None = None,
        safety: SafetyConfig | None = None,
        stop: threading.Event | None = None,
        launch: LaunchPlan | None = None,
        info: dict[str, Any] | None = None,
        step_hook: Callable[[int, Mission], None] | None = None,
        progress: Callable[[int, int, str], None] | None = None,
        log_guard: Any = None,
        gcs_failsafe: str = "require",
        written_params: dict[str, float] | None = None,
    ) -> None:
        self.links = links
        self.log_guard = log_guard
        """Counts failed log writes (run_folder.LogGuard); one failure ends the mission (exit 1)."""
        if gcs_failsafe not in GCS_FAILSAFE_POLICIES:
            raise FlightError(
                f"gcs_failsafe must be one of {', '.join(GCS_FAILSAFE_POLICIES)}, got {gcs_failsafe!r}"
            )
        self.gcs_failsafe = gcs_failsafe
        """require: refuse a vehicle whose FS_GCS_ENABLE is 0; set: switch it on (simulators); override:
        fly anyway (warned)."""
        self._junk_warned: set[str] = set()
        self.written_params = written_params
        """Parameters lfscan wrote into the vehicles' defaults file (SITL): checked against their list."""
        self.unknown_params: dict[str, list[str]] = {}
        self.world = world
        self.env_config = env_config_for_world(env_config, world)
        self.policy = policy
        self.run_dir = Path(run_dir)
        self.events = events
        self.config = config or FlightConfig()
        self.config.validate()
        self.safety = safety or SafetyConfig()
        self.shield = Shield(world, self.safety)
        self.stop = stop or threading.Event()
        self.launch = launch
        self.info = dict(info or {})
        self.step_hook = step_hook
        self.progress = progress
        self.spacing_vox = int(self.env_config.spacing_vox)
        self.origin = world.origin_lla
        self.tracks = {"leader": _Track(links.leader), "follower": _Track(links.follower)}
        self.measured = np.zeros(world.shape, dtype=bool)
        self.measured_before: np.ndarray | None = None
        """A campaign's map at the start of this sortie (`fly --continue`), or None."""
        self.free_count = max(1, world.free_count)
        self.bearing_idx = 0
        self.home_vox = np.zeros(3, dtype=np.int64)
        self.budget = np.asarray(self.env_config.battery_start_frac, dtype=np.float64).copy()
        self.env_tables = make_tables(self.env_config)
        self.steps: list[dict[str, Any]] = []
        self.follower_loop: FollowerLoop | None = None
        self.t_start = time.time()
        self.t_mission_start: float | None = None
        self.t_mission_end: float | None = None
        self.rng = np.random.default_rng(self.config.seed)
        self.battery_start = {"leader": math.nan, "follower": math.nan}
        self.limits = MotionLimits()
        v = world.voxel_m
        self.tol_m = min(self.config.arrive_tolerance_m, 0.3 * v)
        self.rtl_slot = 0
        """Index of this pair's leader in the staggered return altitudes (several pairs: 2 * (p - 1))."""
        self._leader_target: np.ndarray | None = None
        self._leader_target_t = 0.0
        self.floor_vox = 0
        """Voxels with an up index below this are ground for the policy's state (obstacles in its
        observation and action masks): ArduPilot SITL's flat ground (`sitl.floor_vox`); 0 = the world's."""
        self._occupied_floor: np.ndarray | None = None
        self.gas_live: Any = None
        """A gas-observing policy's live features (gas.live.LiveGasFeatures over the run's beams.csv)."""
        self._gas_rec: dict[str, Any] | None = None

    # --- helpers ------------------------------------------------------------------------------

    @property
    def leader(self) -> VehicleLink:
        return self.links.leader

    @property
    def follower(self) -> VehicleLink:
        return self.links.follower

    def _ned(self, s: VehicleState) -> np.ndarray:
        n, e, d = self.world.lla_to_ned(s.lat_deg, s.lon_deg, s.alt_m)
        return np.array([float(n), float(e), float(d)])

    def _vox(self, ned: np.ndarray) -> np.ndarray:
        return self.world.ned_to_voxel(ned[0], ned[1], ned[2]).astype(np.int64)

    def _center(self, vox: np.ndarray) -> np.ndarray:
        n, e, d = self.world.voxel_center_ned(np.asarray(vox))
        return np.array([float(n), float(e), float(d)])

    def coverage(self) -> float:
        return float(np.count_nonzero(self.measured & ~self.world.occupied)) / self.free_count

    def _check(self) -> None:
        """Raise MissionEnd when the flight must end now (stop request, link timeout, battery, errors)."""
        if self.stop.is_set():
            raise MissionEnd("interrupted", "stopped by the user (Ctrl-C)", 130)
        if self.log_guard is not None and self.log_guard.failures:
            raise MissionEnd(
                "log_write_failed",
                f"writing the flight's logs failed ({self.log_guard.first_error}): both return to launch",
                1,
            )
        fl = self.follower_loop
        if fl is not None and fl.error is not None:
            raise fl.error
        self._warn_junk()
        now = time.time()
        for role, tr in self.tracks.items():
            s = tr.link.state()
            age = s.age_s(now)
            if age > self.config.link_loss_s:
                if tr.lost_since is None:
                    tr.lost_since = now - age
                    self.events.log("link_lost", sysid=tr.link.sysid, role=role, silent_s=round(age, 3))
                    if fl is not None:
                        fl.hold()
                    self._hold_others(role)
                if now - tr.lost_since > self.config.link_timeout_s:
                    raise MissionEnd(
                        "link_lost",
                        f"link to the {role} (system {tr.link.sysid}) lost for more than {self.config.link_timeout_s:g} s",
                        1,
                    )
            elif tr.lost_since is not None:
                self.events.log(
                    "link_restored", sysid=tr.link.sysid, role=role, lost_s=round(now - tr.lost_since, 3)
                )
                tr.lost_since = None
                if fl is not None and all(t.lost_since is None for t in self.tracks.values()):
                    fl.resume()
            if self.t_mission_start is not None and s.has_position:
                self._check_battery(role, tr, s)
                if s.custom_mode != CopterMode.GUIDED:
                    raise MissionEnd(
                        "mode_change",
                        f"the {role} left GUIDED (now {s.mode_name}): the vehicle or its pilot took over",
                        1,
                    )

    def _warn_junk(self) -> None:
        """One warning per link once strangers' or broken frames are being refused on it."""
        for role, tr in self.tracks.items():
            if role in self._junk_warned:
                continue
            st = tr.link.relay.stats
            if st.refused >= JUNK_WARN_FRAMES or st.other_autopilots:
                self._junk_warned.add(role)
                self.events.log(
                    "link_junk",
                    role=role,
                    sysid=tr.link.sysid,
                    refused=st.refused,
                    junk_datagrams=st.junk_datagrams,
                    bad_crc_frames=st.bad_crc_frames,
                    foreign_frames=st.foreign_frames,
                    unsigned_frames=st.unsigned_frames,
                    bad_signature_frames=st.bad_signature_frames,
                    other_autopilots=sorted(st.other_autopilots),
                    peer=st.peer,
                )

    def _hold_others(self, lost_role: str) -> None:
        """The vehicles still heard stop where they are (a target at their own position)."""
        for role, tr in self.tracks.items():
            if role == lost_role or tr.lost_since is not None:
                continue
            s = tr.link.state()
            if not (s.has_position and s.armed and not s.on_ground and s.custom_mode == CopterMode.GUIDED):
                continue
            try:
                here = self._ned(s)
                send_checked(
                    tr.link,
                    self.shield,
                    self.events,
                    "hold",
                    here,
                    here,
                    role=role,
                    because=f"{lost_role} link lost",
                )
            except LfscanError as e:
                self.events.log("hold_failed", sysid=tr.link.sysid, role=role, reason=str(e))

    def _check_battery(self, role: str, tr: _Track, s: VehicleState) -> None:
        if not math.isfinite(s.battery_frac):
            return
        need = self.config.battery_reserve_frac + self._charge_home(role, tr, s)
        if s.battery_frac < need:
            raise MissionEnd(
                "battery_reserve",
                f"{role} battery {s.battery_frac * 100:.0f}% is below the reserve to get home ({need * 100:.0f}%)",
                0,
            )

    def _charge_home(self, role: str, tr: _Track, s: VehicleState) -> float:
        """Charge needed to fly home from here at the drain rate seen so far (1.5x margin)."""
        b0 = self.battery_start[role]
        elapsed = time.time() - self.t_start
        if not math.isfinite(b0) or elapsed < 5.0:
            return 0.0
        rate = max(0.0, (b0 - s.battery_frac) / elapsed)
        dist = float(np.linalg.norm(self._ned(s)[:2] - tr.home_ned[:2]))
        up = max(0.0, tr.rtl_alt_m - (s.rel_alt_m if math.isfinite(s.rel_alt_m) else 0.0))
        t_home = dist / max(self.limits.speed_m_s, 0.1) + up / max(self.limits.speed_up_m_s, 0.1)
        t_home += max(tr.rtl_alt_m, 0.0) / max(self.limits.speed_down_m_s, 0.1) + 10.0
        return 1.5 * rate * t_home

    def _wait(
        self, pred: Callable[[VehicleState, VehicleState], bool], timeout_s: float, what: str, on_tick=None
    ) -> None:
        """Wait for `pred(leader, follower)`, checking for every way out; the clock stops during link loss."""
        deadline = time.monotonic() + timeout_s
        last = time.monotonic()
        while True:
            self._check()
            ls, fs = self.leader.state(), self.follower.state()
            if ls.has_position and fs.has_position and pred(ls, fs):
                return
            now = time.monotonic()
            if any(t.lost_since is not None for t in self.tracks.values()):
                deadline += now - last
            last = now
            if now > deadline:
                raise MissionEnd("timeout", f"timed out after {timeout_s:g} s waiting for {what}", 1)
            if on_tick is not None:
                on_tick()
            self.leader.wait_update(0.1)

    def _arrived(self, s: VehicleState, target: np.ndarray) -> bool:
        speed = math.sqrt(s.vn_m_s**2 + s.ve_m_s**2 + s.vd_m_s**2)
        return (
            float(np.linalg.norm(self._ned(s) - target)) < self.tol_m and speed < self.config.arrive_speed_m_s
        )

    def _send_leader(self, target: np.ndarray, action: str, step: int) -> float:
        here = self._ned(self.leader.state())
        _, t = send_checked(
            self.leader, self.shield, self.events, "leader_target", target, here, step=step, action=action
        )
        self._leader_target, self._leader_target_t = target, time.monotonic()
        return t

    def _resend_leader(self, step: int, action: str) -> None:
        if self._leader_target is None or time.monotonic() - self._leader_target_t < self.config.resend_s:
            return
        if any(t.lost_since is not None for t in self.tracks.values()):
            return
        if self._arrived(self.leader.state(), self._leader_target):
            self._leader_target_t = time.monotonic()
            return
        try:
            self._send_leader(self._leader_target, action, step)
        except SafetyError as e:
            self.events.log("leader_target_refused", sysid=self.leader.sysid, reason=str(e))
            self._leader_target_t = time.monotonic()

    def _offset_ned(self) -> np.ndarray:
        dn, de = formation_offset_vox(self.bearing_idx, self.spacing_vox)
        v = self.world.voxel_m
        return np.array([int(dn) * v, int(de) * v, 0.0])

    # --- phases -------------------------------------------------------------------------------

    def _preflight(self) -> None:
        cfg = self.config
        from lfscan_cli.flight.link import DEFAULT_STREAM_HZ, MSG_GLOBAL_POSITION_INT

        rates = dict(DEFAULT_STREAM_HZ)
        rates[MSG_GLOBAL_POSITION_INT] = cfg.stream_rate_hz
        for role, tr in self.tracks.items():
            res = tr.link.request_streams(rates)
            self.events.log(
                "streams", sysid=tr.link.sysid, role=role, results={str(k): v for k, v in res.items()}
            )
        self._wait_ready(cfg.preflight_timeout_s)
        if self.written_params:
            self._check_param_names()
        for role, tr in self.tracks.items():
            s = tr.link.state()
            if s.armed and not s.on_ground:
                raise SafetyError(f"the {role} is already flying: land it before starting a mission")
            if math.isfinite(s.battery_frac) and s.battery_frac < cfg.battery_start_min_frac:
                raise SafetyError(
                    f"{role} battery {s.battery_frac * 100:.0f}% is below the start threshold {cfg.battery_start_min_frac * 100:.0f}%"
                )
            self.battery_start[role] = s.battery_frac
            n, e, d = self.world.lla_to_ned(s.home_lat_deg, s.home_lon_deg, s.home_alt_m)
            tr.home_ned = np.array([float(n), float(e), float(d)])
            ext_n, ext_e, _ = self.shield.extent_m
            out_n = max(0.0, -tr.home_ned[0], tr.home_ned[0] - ext_n)
            out_e = max(0.0, -tr.home_ned[1], tr.home_ned[1] - ext_e)
            off = math.hypot(out_n, out_e)
            if off > cfg.home_max_outside_m:
                raise SafetyError(
                    f"the {role}'s home ({s.home_lat_deg:.6f}, {s.home_lon_deg:.6f}) is {off:,.0f} m outside the "
                    f"world's {ext_n:g} x {ext_e:g} m area (origin {self.origin[0]:.6f}, {self.origin[1]:.6f}): "
                    "wrong world for these vehicles"
                )
        # Controller limits for the predictive model, as the leader's autopilot has them.
        names = {"speed_m_s": "WPNAV_SPEED", "speed_up_m_s": "WPNAV_SPEED_UP", "speed_down_m_s": "WPNAV_SPEED_DN",
                 "accel_m_s2": "WPNAV_ACCEL", "accel_z_m_s2": "WPNAV_ACCEL_Z"}  # fmt: skip
        got: dict[str, float] = {}
        for key, pname in names.items():
            try:
                val = self.leader.get_param(pname, timeout_s=2.0) / 100.0
                if val > 0:
                    got[key] = val
            except FlightError:
                pass
        self.limits = dataclasses.replace(MotionLimits(), **got)
        self.events.log("limits", **dataclasses.asdict(self.limits))
        # Staggered return altitudes, both above the highest obstacle of the world and inside the volume.
        alts = return_altitudes_m(
            self.world,
            self.shield,
            [-tr.home_ned[2] for tr in self.tracks.values()],
            cfg.rtl_stagger_m,
            self.rtl_slot,
        )
        for (role, tr), alt_m in zip(self.tracks.items(), alts, strict=True):
            tr.rtl_alt_m = alt_m
            try:
                tr.link.set_param("RTL_ALT", round(tr.rtl_alt_m * 100.0))
                self.events.log("rtl_alt", sysid=tr.link.sysid, role=role, rtl_alt_m=tr.rtl_alt_m)
            except FlightError as e:
                raise SafetyError(f"cannot set the {role}'s return altitude: {e}") from None

    def _check_gas_feed(self) -> None:
        """A policy that observes gas flies only with live gas features (before anything arms)."""
        from lfscan_cli.env.observation import gas_obs_size

        if gas_obs_size(self.env_config) > 0 and self.gas_live is None:
            raise FlightError(
                "this policy observes gas ([gas] observe) and the flight has no live gas features "
                "(fly --gas PLUME.toml records the simulated laser's beams and feeds them)"
            )

    def _wait_ready(self, timeout_s: float) -> None:
        links = {role: tr.link for role, tr in self.tracks.items()}

        def shown(role: str, why: str) -> None:
            if self.progress is not None:
                self.progress(0, self.config.max_steps, f"{role}: waiting for {why}")

        try:
            wait_ready(links, self.events, timeout_s, stop=self.stop, on_wait=shown)
        except WaitCancelled:
            raise MissionEnd("interrupted", "stopped by the user (Ctrl-C)", 130) from None

    def _check_param_names(self) -> None:
        links = {role: tr.link for role, tr in self.tracks.items()}
        self.unknown_params = check_param_names(links, self.events, self.written_params or {})

    def _check_gcs_failsafe(self) -> None:
        links = {role: tr.link for role, tr in self.tracks.items()}
        check_gcs_failsafe(links, self.events, self.gcs_failsafe, self.config.link_timeout_s)

    def _takeoff(self) -> None:
        cfg = self.config
        if self.launch is None:
            self.launch = launch_from_homes(
                self.world,
                self.shield,
                self.tracks["leader"].home_ned,
                self.tracks["follower"].home_ned,
                self.spacing_vox,
                cfg.start_agl_vox,
            )
        lp = self.launch
        self.home_vox = lp.leader_vox.copy()
        self.bearing_idx = int(lp.bearing_idx)
        start_alt_up = float(self._center(lp.leader_vox)[2]) * -1.0
        # Take off straight up over each launch point; the climb's column must be free.
        for role, tr in self.tracks.items():
            col_top = np.array([tr.home_ned[0], tr.home_ned[1], -start_alt_up])
            why = self.shield.violation(tuple(col_top), tuple(tr.home_ned + np.array([0, 0, -0.5])))
            if why is not None:
                raise SafetyError(f"the {role} cannot take off to the start altitude over its home: {why}")
        self._check_gcs_failsafe()
        deadline = time.monotonic() + cfg.preflight_timeout_s
        for role, tr in self.tracks.items():
            tr.link.set_mode("GUIDED", timeout_s=10.0, cancel=self.stop)
            self.events.log("mode", sysid=tr.link.sysid, role=role, mode="GUIDED")
            while True:
                self._check()
                try:
                    tr.link.arm()
                    break
                except FlightError as e:
                    if time.monotonic() > deadline:
                        why = tr.link.prearm_reason()
                        raise FlightError(
                            f"the {role} does not arm: {e}"
                            + (f" (last pre-arm report: {why})" if why and why not in str(e) else "")
                        ) from None
                    self.events.log("arm_retry", sysid=tr.link.sysid, role=role, reason=str(e))
                    # Pre-arm checks clear by themselves (GPS, EKF): give them a moment, woken by telemetry.
                    tr.link.wait_update(0.5)
            self.events.log("armed", sysid=tr.link.sysid, role=role)
        for role, tr in self.tracks.items():
            rel = start_alt_up - (-tr.home_ned[2])
            tr.link.takeoff(rel)
            self.events.log("takeoff", sysid=tr.link.sysid, role=role, rel_alt_m=rel)
        self._wait(
            lambda ls, fs: all(abs(-self._ned(s)[2] - start_alt_up) < max(self.tol_m, 0.5) for s in (ls, fs)),
            cfg.takeoff_timeout_s,
            "both vehicles to reach the start altitude",
        )

    def _formation(self) -> None:
        lp = self.launch
        assert lp is not None
        lt = self._center(lp.leader_vox)
        ft = self._center(lp.follower_vox)
        self._send_leader(lt, "formation", 0)
        send_checked(
            self.follower, self.shield, self.events, "formation_target", ft, self._ned(self.follower.state())
        )

        def resend() -> None:
            self._resend_leader(0, "formation")

        self._wait(
            lambda ls, fs: self._arrived(ls, lt) and self._arrived(fs, ft),
            self.config.step_timeout_s,
            "both vehicles to reach formation",
            on_tick=resend,
        )
        fl = FollowerLoop(
            self.leader,
            self.follower,
            self.shield,
            self.events,
            mode=self.config.follower_mode,
            rate_hz=self.config.follower_rate_hz,
            stale_s=self.config.link_loss_s,
            limits=self.limits,
            path_tolerance_m=self.tol_m,
        )
        self.follower_loop = fl
        fl.start()
        fl.set_formation(self._offset_ned())
        self._measure()

    def _state(self) -> Any:
        from lfscan_cli.env.state import ScanState

        ls, fs = self.leader.state(), self.follower.state()
        lv = self._vox(self._ned(ls))
        fv = self._vox(self._ned(fs))
        return ScanState(
            occupied=self._occupied()[None],
            measured=self.measured[None],
            leader_vox=lv[None].astype(np.int64),
            follower_vox=fv[None].astype(np.int64),
            bearing_idx=np.array([self.bearing_idx], dtype=np.int64),
            home_vox=self.home_vox[None].astype(np.int64),
            battery_frac=self.budget[None].astype(np.float32),
            step_idx=np.array([len(self.steps)], dtype=np.int64),
            spacing_vox=self.spacing_vox,
        )

    def _occupied(self) -> np.ndarray:
        """The world's occupancy as the policy sees it: with `floor_vox`, everything below it is ground."""
        if self.floor_vox <= 0:
            return self.world.occupied
        if self._occupied_floor is None:
            occ = self.world.occupied.copy()
            occ[:, :, : self.floor_vox] = True
            self._occupied_floor = occ
        return self._occupied_floor

    def _choose(self, state: Any) -> tuple[int, int, np.ndarray]:
        """(action flown, action the policy chose, shield mask)."""
        from lfscan_cli.env import build_observation

        gas = None
        if self.gas_live is not None:  # the beams since the previous decision, as the env's features
            feats, self._gas_rec = self.gas_live.decide(state.leader_vox[0], state.follower_vox[0])
            self.events.log("gas_features", step=int(state.step_idx[0]), **self._gas_rec)
            gas = feats[None]
        obs = build_observation(state, self.env_config, gas_features=gas)
        chosen = int(np.asarray(self.policy.act(obs, state)).reshape(-1)[0])
        mask = self.shield.action_mask(
            state.leader_vox[0], state.follower_vox[0], self.bearing_idx, self.spacing_vox
        )
        if 0 <= chosen < NUM_ACTIONS and mask[chosen]:
            return chosen, chosen, mask
        allowed = [a for a in range(NUM_ACTIONS) if mask[a] and a != RETURN]
        flown = int(self.rng.choice(allowed)) if allowed else RETURN
        return flown, chosen, mask

    def _measure(self) -> int:
        """Mark the beam between the two actual positions as measured; returns the voxels new to it."""
        ls, fs = self.leader.state(), self.follower.state()
        lv, fv = self._vox(self._ned(ls)), self._vox(self._ned(fs))
        line = measured_line(self.world.occupied, lv, fv)
        before = int(np.count_nonzero(self.measured))
        if len(line):
            self.measured[line[:, 0], line[:, 1], line[:, 2]] = True
        new = int(np.count_nonzero(self.measured)) - before
        return new

    def _drain(self, action: int, happened: bool, bearing_before: int, leader_vox: np.ndarray) -> None:
        """Spend the policy's battery budget for one step by the environment's own rule (env.battery)."""
        home_cost = rtl_cost_frac(np.asarray(leader_vox)[None], self.home_vox[None], self.env_config)
        drain = step_drain_frac(
            self.env_tables, np.array([action]), np.array([happened]), np.array([bearing_before]), home_cost
        )[0]
        self.budget = np.maximum(self.budget - drain, 0.0)

    def _step(self, k: int) -> None:
        """Fly step `k`; MissionEnd when the policy returns or its battery budget only covers the way home."""
        state = self._state()
        action, chosen, mask = self._choose(state)
        if action != chosen:
            self.events.log(
                "shield_override",
                step=k,
                chosen=ACTION_NAMES[chosen] if 0 <= chosen < NUM_ACTIONS else chosen,
                flown=ACTION_NAMES[action],
                mask=[ACTION_NAMES[a] for a in range(NUM_ACTIONS) if mask[a]],
            )
        name = ACTION_NAMES[action]
        gas = {"gas": self._gas_rec} if self._gas_rec is not None else {}
        if action == RETURN:
            self.steps.append({"step": k, "action": name, "t_unix_s": time.time(), "new_voxels": 0, **gas})
            raise MissionEnd("return_action", "the policy chose to return", 0)
        leader_path_vox, follower_path_vox, bearing_after = self.shield.action_targets(
            state.leader_vox[0], state.follower_vox[0], self.bearing_idx, self.spacing_vox, action
        )
        fl = self.follower_loop
        assert fl is not None
        leader_target_ned = self._center(leader_path_vox[-1])
        orbit = action in (ORBIT_CW, ORBIT_CCW)
        if orbit:
            self.events.log(
                "orbit", step=k, action=name, bearing_from=self.bearing_idx, bearing_to=bearing_after
            )
            self._send_leader(leader_target_ned, name, k)
            fl.set_path([self._center(v) for v in follower_path_vox[1:]])
            follower_target_ned = self._center(follower_path_vox[-1])
        else:
            t_cmd = self._send_leader(leader_target_ned, name, k)
            fl.set_leader_plan(self._center(leader_path_vox[0]), leader_target_ned, t_cmd)
            fl.set_formation(self._offset_ned())
            follower_target_ned = leader_target_ned + self._offset_ned()
        self._wait(
            lambda lead, foll: (
                self._arrived(lead, leader_target_ned) and self._arrived(foll, follower_target_ned)
            ),
            self.config.step_timeout_s,
            f"step {k} ({name}) targets",
            on_tick=lambda: self._resend_leader(k, name),
        )
        self._drain(action, True, self.bearing_idx, state.leader_vox[0])
        if orbit:
            self.bearing_idx = bearing_after
            fl.set_formation(self._offset_ned())
        new = self._measure()
        leader_state, follower_state = self.leader.state(), self.follower.state()
        rec = {
            "step": k,
            "action": name,
            "t_unix_s": time.time(),
            "leader_vox": self._vox(self._ned(leader_state)).tolist(),
            "follower_vox": self._vox(self._ned(follower_state)).tolist(),
            "bearing_idx": self.bearing_idx,
            "new_voxels": new,
            "coverage": self.coverage(),
            "budget": self.budget.tolist(),
            **gas,
        }
        self.steps.append(rec)
        self.events.log("step", **rec)
        self._write_coverage()
        self._write_summary(
            {"status": "flying", "steps": len(self.steps), "coverage": self.coverage(), **self.info}
        )
        if self.progress is not None:
            self.progress(k + 1, self.config.max_steps, f"{name} cov {self.coverage() * 100:.1f}%")
        if self.step_hook is not None:
            self.step_hook(k, self)
        need = rtl_cost_frac(self._state().leader_vox, self.home_vox[None], self.env_config)[0]
        if np.any(self.budget < need + self.env_config.battery_reserve_frac):
            raise MissionEnd("budget", "the policy's battery budget only just covers the way home", 0)

    # --- the way out ------------------------------------------------------------------------

    def _reposition_for_rtl(self, role: str, tr: _Track) -> None:
        """Move a vehicle that has an obstacle above it (a tree crown, an overhang) to the nearest
        voxel with open sky up to its return altitude, through shield-checked targets."""
        s = tr.link.state()
        if not (s.armed and not s.on_ground and s.custom_mode == CopterMode.GUIDED and s.has_position):
            return
        if s.age_s() > self.config.link_loss_s:
            return
        v = self.world.voxel_m
        rtl_up = -tr.home_ned[2] + tr.rtl_alt_m
        path = escape_path(self.world, self.shield, self._vox(self._ned(s)), int(math.floor(rtl_up / v)))
        if not path:
            if path is None:
                self.events.log("rtl_column_blocked", sysid=tr.link.sysid, role=role)
            return
        self.events.log("rtl_reposition", sysid=tr.link.sysid, role=role, path=[p.tolist() for p in path])
        for vox in path:
            target = self._center(vox)
            deadline = time.monotonic() + self.config.step_timeout_s
            while True:
                cur = tr.link.state()
                if self._arrived(cur, target):
                    break
                if time.monotonic() > deadline:
                    raise FlightError(f"the {role} did not reach {vox.tolist()} on its way to open sky")
                send_checked(
                    tr.link, self.shield, self.events, "rtl_reposition_target", target, self._ned(cur)
                )

                def reached(st: VehicleState, t: np.ndarray = target) -> bool:
                    return self._arrived(st, t)

                try:
                    tr.link.wait_until(reached, self.config.resend_s, "reposition")
                except FlightError:
                    pass

    def _return_both(self) -> dict[str, Any]:
        """RTL both (in parallel, retried through outages), wait until landed and disarmed."""
        cfg = self.config
        if self.follower_loop is not None:
            self.follower_loop.stop()
        out: dict[str, Any] = {}
        errors: dict[str, str] = {}

        def rtl(role: str, tr: _Track) -> None:
            try:
                s = tr.link.state()
                if not s.armed and s.on_ground:
                    out[role] = "on_ground"
                    return
                if s.armed and s.on_ground and s.age_s() < cfg.link_loss_s:
                    # Armed but never off the ground (takeoff refused, stopped early): just disarm.
                    try:
                        tr.link.disarm()
                        out[role] = "disarmed_on_ground"
                        self.events.log("disarmed", sysid=tr.link.sysid, role=role)
                        return
                    except LfscanError:
                        pass
                try:
                    self._reposition_for_rtl(role, tr)
                except LfscanError as e:
                    self.events.log("rtl_reposition_failed", sysid=tr.link.sysid, role=role, reason=str(e))
                tr.link.set_mode("RTL", timeout_s=cfg.link_timeout_s + 20.0)
                out[role] = "rtl"
                self.events.log("mode", sysid=tr.link.sysid, role=role, mode="RTL")
            except LfscanError as e:
                errors[role] = str(e)

        threads = [threading.Thread(target=rtl, args=(r, t), daemon=True) for r, t in self.tracks.items()]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if self.progress is not None:
            self.progress(len(self.steps), self.config.max_steps, "both in RTL: landing")
        for role, why in errors.items():
            self.events.log("rtl_failed", role=role, reason=why)
            # RTL refused: LAND where it is is the next safest thing.
            try:
                self.tracks[role].link.set_mode("LAND", timeout_s=10.0)
                self.events.log("mode", sysid=self.tracks[role].link.sysid, role=role, mode="LAND")
            except LfscanError as e:
                self.events.log("land_failed", role=role, reason=str(e))
        deadline = time.monotonic() + cfg.land_timeout_s
        landed: dict[str, bool] = {}
        for role, tr in self.tracks.items():
            try:
                tr.link.wait_until(
                    lambda s: s.on_ground and not s.armed,
                    max(1.0, deadline - time.monotonic()),
                    "landing and disarming",
                )
                landed[role] = True
            except FlightError:
                s = tr.link.state()
                if s.on_ground and s.armed:
                    try:
                        tr.link.disarm()
                        landed[role] = True
                        continue
                    except LfscanError:
                        pass
                landed[role] = False
            self.events.log("landed" if landed[role] else "not_landed", sysid=tr.link.sysid, role=role)
        result: dict[str, Any] = {}
        for role, tr in self.tracks.items():
            s = tr.link.state()
            dist = float(np.linalg.norm(self._ned(s)[:2] - tr.home_ned[:2])) if s.has_position else math.nan
            result[role] = {
                "sysid": tr.link.sysid,
                "landed": bool(landed.get(role, False) and s.on_ground),
                "disarmed": not s.armed,
                "mode": s.mode_name,
                "distance_from_launch_m": dist,
                "battery_frac": s.battery_frac,
                "rtl_alt_m": tr.rtl_alt_m,
            }
        return result

    # --- run ----------------------------------------------------------------------------------

    def run(self) -> FlightResult:
        """Fly the mission and return the summary; never leaves a vehicle in the air if the link holds."""
        end = MissionEnd("max_steps", "step limit reached", 0)
        self.events.log("flight_start", follower_mode=self.config.follower_mode, **self.info)
        try:
            self._write_summary({"status": "flying", **self.info})
            self._check_gas_feed()
            self._preflight()
            self._takeoff()
            self._formation()
            self.t_mission_start = time.time()
            self.events.log("mission_start")
            steps = min(self.config.max_steps, int(self.env_config.max_steps))
            for k in range(steps):
                self._step(k)
        except MissionEnd as e:
            end = e
        except KeyboardInterrupt:
            end = MissionEnd("interrupted", "stopped by the user (Ctrl-C)", 130)
        except LfscanError as e:
            end = MissionEnd("error", str(e), 1)
        except Exception as e:  # noqa: BLE001 - any failure still brings both vehicles home
            end = MissionEnd("error", f"{type(e).__name__}: {e}", 1)
        finally:
            self.t_mission_end = time.time()
            self.events.log("mission_end", reason=end.reason, message=end.message)
            if self.progress is not None:
                self.progress(len(self.steps), self.config.max_steps, "returning to launch")
            try:
                vehicles = self._return_both()
            except BaseException as e:  # noqa: BLE001
                vehicles = {"error": f"{type(e).__name__}: {e}"}
                end = MissionEnd("error", f"return to launch failed: {e}", 1)
        if self.log_guard is not None and self.log_guard.failures and end.exit_code == 0:
            end = MissionEnd(
                "log_write_failed", f"writing the flight's logs failed ({self.log_guard.first_error})", 1
            )
        try:
            self._write_coverage()
        except OSError as e:
            self.events.log("log_write_failed", what="coverage.npz", reason=e.strerror or str(e))
        summary = self._finish_summary(end, vehicles)
        return FlightResult(summary, end.exit_code, end.message)

    # --- outputs ------------------------------------------------------------------------------

    def _write_coverage(self) -> None:
        tracks = {role: (list(tr.link.track), tr.home_ned) for role, tr in self.tracks.items()}
        write_coverage(
            self.run_dir, self.world, self.measured, self.home_vox, self.steps, tracks,
            measured_before=self.measured_before, campaign_sortie=int(self.info.get("campaign_sortie") or 1),
        )  # fmt: skip

    def _write_summary(self, summary: dict[str, Any]) -> None:
        write_summary(self.run_dir, summary)

    def _finish_summary(self, end: MissionEnd, vehicles: dict[str, Any]) -> dict[str, Any]:
        from lfscan_cli.flight.safety import audit_tlog

        fl = self.follower_loop
        landed = (
            all(isinstance(v, dict) and v.get("landed") and v.get("disarmed") for v in vehicles.values())
            and len(vehicles) == 2
        )
        try:
            audit = audit_tlog(self.run_dir / "flight.tlog", self.shield).to_dict()
        except Exception as e:  # noqa: BLE001 - the summary must be written whatever the replay does
            audit = {"error": f"{type(e).__name__}: {e}"}
        loop = fl.stats.summary(fl.latencies_s) if fl is not None else {"samples": 0}
        if fl is not None and self.t_mission_start is not None and self.t_mission_end is not None:
            span = max(1e-3, self.t_mission_end - self.t_mission_start)
            loop["sends"] = fl.stats.sends
            loop["rate_hz"] = fl.stats.sends / span
            loop["refused"] = fl.stats.refused
            loop["held"] = fl.stats.held
        loop["paper_command_propagation_ms"] = PAPER_COMMAND_PROPAGATION_MS
        summary = {
            "status": "done",
            "end_reason": end.reason,
            "message": end.message,
            "exit_code": end.exit_code,
            "steps": len([s for s in self.steps if s["action"] != "return"]),
            "coverage": self.coverage(),
            "duration_s": time.time() - self.t_start,
            "mission_s": (self.t_mission_end - self.t_mission_start)
            if self.t_mission_start is not None and self.t_mission_end is not None
            else 0.0,
            "landed": landed,
            "follower_mode": self.config.follower_mode,
            # The lag is the analysis layer's (`lfscan latency RUN`); the caller adds it (report.record_lag).
            "follower_lag_s": None,
            "follower_lag_verdict": "not computed by the flight (see lfscan latency RUN)",
            "follower_lag_ci95_s": None,
            "loop_latency": loop,
            "vehicles": vehicles,
            "targets_audit": audit,
            "shield": {"checked": self.shield.checked, "refused": self.shield.refused},
            "links": self.links.hub.relay_stats(),
            "unknown_params": self.unknown_params,
            "policy_budget_left": self.budget.tolist(),
            "flight_config": to_dict(self.config),
            "safety_config": to_dict(self.safety),
            **self.info,
        }
        if self.log_guard is not None and self.log_guard.failures:
            summary["log_write_failures"] = self.log_guard.failures
            summary["log_write_error"] = self.log_guard.first_error
        try:
            self._write_summary(summary)
        except OSError as e:
            summary["summary_write_error"] = e.strerror or str(e)
        return {"run_dir": str(self.run_dir), **summary}
