"""The follower loop: its own thread, commanding the follower at >= 14 Hz.

Modes (`FollowerLoop.mode`):

- mirror (the paper's scheme): on every leader position received, target = that position + the
  formation offset. The follower can only start to move once the leader's motion shows up in the
  leader's telemetry, so it lags by the leader's response time plus telemetry and command delays.
- predictive: the mission tells the loop what the leader was commanded (`set_leader_plan`: from where,
  to where, when). The loop predicts the leader's reference motion with the autopilot's own position
  controller model (square-root controller, speed and acceleration limits) and commands the follower
  to that reference + offset, with the reference velocity as feed-forward
  (SET_POSITION_TARGET_GLOBAL_INT position + velocity). Both vehicles then receive their motion at the
  same time and move together; once the leader has arrived the loop falls back to mirroring, which
  corrects any drift.

Orbits are flown with `set_path()`: the follower follows the arc waypoints in order (both modes).

The loop is woken by the leader's position callback (which only stores the sample and notifies), and
otherwise ticks at `rate_hz`, re-sending the current target so a lost packet is replaced quickly.
Every target goes through the safety shield; refused targets are not sent and are logged. While the
leader's or the follower's telemetry is older than `stale_s` the loop holds (sends nothing), so the
follower keeps its last target.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from lfscan_cli.errors import LfscanError, SafetyError
from lfscan_cli.flight.link import VehicleLink, VehicleState
from lfscan_cli.flight.safety import Shield
from lfscan_cli.flight.targets import send_checked


@dataclass
class MotionLimits:
    """Autopilot position-controller limits (ArduCopter WPNAV_*), SI units."""

    speed_m_s: float = 5.0
    speed_up_m_s: float = 2.5
    speed_down_m_s: float = 1.5
    accel_m_s2: float = 2.5
    accel_z_m_s2: float = 1.0


def _sqrt_speed(dist_m: float, accel_m_s2: float, kp: float, vmax: float) -> float:
    """ArduPilot's square-root controller: the speed toward a target that still allows stopping on it."""
    if dist_m <= 0:
        return 0.0
    linear = accel_m_s2 / (kp * kp)
    v = math.sqrt(2.0 * accel_m_s2 * (dist_m - linear / 2.0)) if dist_m > linear else kp * dist_m
    return min(v, vmax)


class MotionProfile:
    """Predicted straight-line motion of a vehicle sent from `p0` to `p1` (NED metres) at `t0_unix_s`.

    Integrates the square-root position controller with the acceleration limit (the controller
    ArduCopter and the embedded simulator use) along the segment, at 50 Hz, once.
    """

    def __init__(
        self, p0: np.ndarray, p1: np.ndarray, t0_unix_s: float, limits: MotionLimits, dt_s: float = 0.02
    ):
        self.p0 = np.asarray(p0, dtype=np.float64)
        self.p1 = np.asarray(p1, dtype=np.float64)
        self.t0 = float(t0_unix_s)
        d = self.p1 - self.p0
        self.length_m = float(np.linalg.norm(d))
        self.unit = d / self.length_m if self.length_m > 1e-9 else np.zeros(3)
        horiz = math.hypot(d[0], d[1])
        if horiz >= abs(d[2]):
            vmax, acc = limits.speed_m_s, limits.accel_m_s2
        else:
            vmax = limits.speed_down_m_s if d[2] > 0 else limits.speed_up_m_s
            acc = limits.accel_z_m_s2
        s, v = 0.0, 0.0
        ss, vs = [0.0], [0.0]
        # Bounded: at worst the crawl of the linear zone; 600 s is far beyond any step.
        for _ in range(int(600 / dt_s)):
            want = _sqrt_speed(self.length_m - s, acc, 1.0, vmax)
            v += max(-acc * dt_s, min(acc * dt_s, want - v))
            s = min(self.length_m, s + v * dt_s)
            ss.append(s)
            vs.append(v)
            if self.length_m - s < 0.01 and v < 0.05:
                break
        self.dt_s = dt_s
        self._s = np.asarray(ss)
        self._v = np.asarray(vs)
        self.duration_s = dt_s * (len(ss) - 1)

    def at(self, t_unix_s: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """(position NED, velocity NED, finished) of the reference at time `t_unix_s`."""
        x = (t_unix_s - self.t0) / self.dt_s
        if x <= 0:
            return self.p0.copy(), np.zeros(3), False
        if x >= len(self._s) - 1:
            return self.p1.copy(), np.zeros(3), True
        i = int(x)
        f = x - i
        s = self._s[i] * (1 - f) + self._s[i + 1] * f
        v = self._v[i] * (1 - f) + self._v[i + 1] * f
        return self.p0 + self.unit * s, self.unit * v, False


@dataclass
class LoopStats:
    """The loop's own latency: leader position received -> follower target sent (seconds)."""

    sends: int = 0
    triggered: int = 0
    refused: int = 0
    held: int = 0

    def summary(self, latencies_s: list[float]) -> dict:
        a = np.asarray(latencies_s, dtype=np.float64)
        if a.size == 0:
            return {"samples": 0, "median_ms": None, "p95_ms": None, "max_ms": None}
        return {
            "samples": int(a.size),
            "median_ms": float(np.median(a) * 1e3),
            "p95_ms": float(np.percentile(a, 95) * 1e3),
            "max_ms": float(a.max() * 1e3),
        }


class FollowerLoop:
    """Commands the follower from the leader's telemetry (see the module docstring)."""

    def __init__(
        self,
        leader: VehicleLink,
        follower: VehicleLink,
        shield: Shield,
        events: Any,
        *,
        mode: str = "mirror",
        rate_hz: float = 20.0,
        stale_s: float = 2.0,
        limits: MotionLimits | None = None,
        path_tolerance_m: float = 1.0,
    ) -> None:
        if mode not in ("mirror", "predictive"):
            raise LfscanError(f"follower mode must be mirror or predictive, got {mode!r}")
        if rate_hz < 14.0:
            raise LfscanError(f"follower loop rate must be at least 14 Hz, got {rate_hz:g}")
        self.leader = leader
        self.follower = follower
        self.shield = shield
        self.events = events
        self.mode = mode
        self.period_s = 1.0 / rate_hz
        self.stale_s = stale_s
        self.limits = limits or MotionLimits()
        self.path_tolerance_m = path_tolerance_m
        origin = shield.world.origin_lla
        self._origin = origin
        self._cond = threading.Condition()
        self._leader_sample: VehicleState | None = None
        self._new_sample = False
        self._offset_ned: np.ndarray | None = None
        self._plan: MotionProfile | None = None
        self._plan_target: np.ndarray | None = None
        self._path: list[np.ndarray] = []
        self._path_i = 0
        self._active = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = LoopStats()
        self.latencies_s: list[float] = []
        self.error: BaseException | None = None
        self._last_refusal_log = 0.0
        self.last_target_ned: np.ndarray | None = None

    # --- control from the mission thread ------------------------------------------------------

    def start(self) -> None:
        self.leader.add_position_listener(self._on_leader_position)
        self._thread = threading.Thread(target=self._run, name="follower-loop", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.leader.remove_position_listener(self._on_leader_position)
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def set_formation(self, offset_ned_m: np.ndarray) -> None:
        """Keep the follower at the leader + `offset_ned_m` (north, east, down metres); activates the loop."""
        with self._cond:
            self._offset_ned = np.asarray(offset_ned_m, dtype=np.float64).copy()
            self._path = []
            self._active = True
            self._cond.notify_all()

    def set_leader_plan(self, p0_ned: np.ndarray, p1_ned: np.ndarray, t_cmd_unix_s: float) -> None:
        """The leader was just commanded from `p0_ned` to `p1_ned` (predictive mode uses this)."""
        prof = MotionProfile(p0_ned, p1_ned, t_cmd_unix_s, self.limits)
        with self._cond:
            self._plan = prof
            self._plan_target = np.asarray(p1_ned, dtype=np.float64).copy()
            self._cond.notify_all()

    def set_path(self, waypoints_ned: list[np.ndarray]) -> None:
        """Fly the follower through `waypoints_ned` in order and hold at the last (orbits)."""
        with self._cond:
            self._path = [np.asarray(w, dtype=np.float64).copy() for w in waypoints_ned]
            self._path_i = 0
            self._active = True
            self._cond.notify_all()

    def path_done(self) -> bool:
        with self._cond:
            return not self._path or self._path_i >= len(self._path) - 1

    def resume(self) -> None:
        """Undo `hold()`: go on with the formation or path that was set."""
        with self._cond:
            self._active = self._offset_ned is not None or bool(self._path)
            self._cond.notify_all()

    def hold(self) -> None:
        """Send nothing more until set_formation/set_path (the follower keeps its last target)."""
        with self._cond:
            self._active = False

    # --- MAVSDK callback thread: store and notify only ----------------------------------------

    def _on_leader_position(self, s: VehicleState) -> None:
        with self._cond:
            self._leader_sample = s
            self._new_sample = True
            self._cond.notify_all()

    # --- the loop -----------------------------------------------------------------------------

    def _to_ned(self, s: VehicleState) -> np.ndarray:
        n, e, d = self.shield.world.lla_to_ned(s.lat_deg, s.lon_deg, s.alt_m)
        return np.array([float(n), float(e), float(d)])

    def _run(self) -> None:
        next_tick = time.monotonic()
        try:
            while not self._stop.is_set():
                with self._cond:
                    while not self._new_sample and not self._stop.is_set():
                        left = next_tick - time.monotonic()
                        if left <= 0:
                            break
                        self._cond.wait(timeout=left)
                    triggered = self._new_sample
                    self._new_sample = False
                    sample = self._leader_sample
                    active = self._active
                    offset = self._offset_ned
                    plan = self._plan
                    plan_target = self._plan_target
                    path = self._path
                    path_i = self._path_i
                now_m = time.monotonic()
                # A send on a fresh sample restarts the tick: the rate is max(leader rate, rate_hz).
                if triggered or now_m >= next_tick:
                    next_tick = now_m + self.period_s
                if self._stop.is_set():
                    break
                if not active or sample is None:
                    continue
                self._step(sample, triggered, offset, plan, plan_target, path, path_i)
        except BaseException as e:  # noqa: BLE001 - reported to the mission thread, which ends the flight
            self.error = e

    def _step(
        self,
        sample: VehicleState,
        triggered: bool,
        offset: np.ndarray | None,
        plan: MotionProfile | None,
        plan_target: np.ndarray | None,
        path: list[np.ndarray],
        path_i: int,
    ) -> None:
        now = time.time()
        fstate = self.follower.state()
        if (
            now - sample.t_position_unix_s > self.stale_s
            or fstate.age_s(now) > self.stale_s
            or not fstate.has_position
        ):
            self.stats.held += 1
            return
        f_ned = self._to_ned(fstate)
        vel: tuple[float, float, float] | None = None
        kind = self.mode
        if path:
            i = path_i
            while i < len(path) - 1 and np.linalg.norm(path[i] - f_ned) < self.path_tolerance_m:
                i += 1
            if i != path_i:
                with self._cond:
                    if self._path is path:
                        self._path_i = i
            target = path[i]
            kind = "path"
        else:
            if offset is None:
                return
            l_ned = self._to_ned(sample)
            target = l_ned + offset
            if self.mode == "predictive" and plan is not None and plan_target is not None:
                ref, vref, finished = plan.at(now + self.period_s)
                arrived = np.linalg.norm(l_ned - plan_target) < 0.5
                if not finished:
                    target = ref + offset
                    vel = (float(vref[0]), float(vref[1]), float(vref[2]))
                elif not arrived and now - plan.t0 < plan.duration_s + 5.0:
                    # Reference done, leader still on its way (it answers later than the model):
                    # hold the end point instead of pulling the follower back to the leader.
                    target = plan_target + offset
        try:
            _, t_send = send_checked(
                self.follower,
                self.shield,
                self.events,
                "follower_target",
                target,
                f_ned,
                vel_ned_m_s=vel,
                mode=kind,
                leader_sample_t_unix_s=sample.t_position_unix_s,
                leader_time_boot_ms=sample.time_boot_ms,
                triggered=triggered,
            )
        except SafetyError as e:
            self.stats.refused += 1
            if now - self._last_refusal_log > 1.0:
                self._last_refusal_log = now
                self.events.log("follower_target_refused", sysid=self.follower.sysid, reason=str(e))
            return
        self.last_target_ned = np.asarray(target, dtype=np.float64)
        self.stats.sends += 1
        if triggered:
            self.stats.triggered += 1
            self.latencies_s.append(t_send - sample.t_position_unix_s)
