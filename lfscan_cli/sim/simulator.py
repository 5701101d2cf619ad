"""The simulator: N copters served by one background thread in real (wall-clock) time."""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import pymap3d

from lfscan_cli.errors import SimError
from lfscan_cli.sim.config import DEFAULT_HOME_LLA, FaultConfig, SimConfig
from lfscan_cli.sim.link import LinkStats
from lfscan_cli.sim.physics import Terrain
from lfscan_cli.sim.vehicle import SimVehicle, VehicleTruth

_FAULT_FIELDS = {f.name for f in fields(FaultConfig)}


CLOCK_WINDOW_S = 5.0
"""The simulator compares simulated with wall-clock time over windows of this length."""
SLOW_BELOW = 0.9
"""A window in which less than this share of real time was simulated counts as falling behind."""
RECOVERED_ABOVE = 0.98


class ClockMonitor:
    """Counts simulated against wall-clock time; says when the simulator falls behind real time.

    Two ways of falling behind, both measured per window: the physics steps lag (the loop drops the
    time it missed rather than replay a backlog), or a loop turn takes longer than a telemetry
    interval, so scheduled messages are skipped and every stream runs below its rate. `observe`
    returns an event dict when the state changes (slow, or back to real time), else None.
    """

    def __init__(self, start: float, vehicles: int) -> None:
        self.vehicles = vehicles
        self.window_start = start
        self.simulated_s = 0.0
        self._sent0 = self._missed0 = 0
        self.slow = False
        self.real_time_factor = 1.0
        """Simulated seconds per wall-clock second in the last whole window."""
        self.telemetry_factor = 1.0
        """Scheduled telemetry messages sent / due in the last whole window."""

    def stepped(self, dt: float) -> None:
        self.simulated_s += dt

    def observe(self, now: float, sent: int, missed: int) -> dict[str, Any] | None:
        """`sent`/`missed`: all vehicles' scheduled telemetry so far (Telemetry.sent, .missed)."""
        wall = now - self.window_start
        if wall < CLOCK_WINDOW_S:
            return None
        d_sent, d_missed = sent - self._sent0, missed - self._missed0
        self._sent0, self._missed0 = sent, missed
        self.real_time_factor = self.simulated_s / wall
        self.telemetry_factor = d_sent / (d_sent + d_missed) if d_sent + d_missed else 1.0
        self.window_start, self.simulated_s = now, 0.0
        factor = min(self.real_time_factor, self.telemetry_factor)
        if factor < SLOW_BELOW and not self.slow:
            self.slow = True
            return self._event(
                "sim_clock_slow",
                f"the simulator falls behind real time with {self.vehicles} vehicles: "
                f"{self.real_time_factor:.2f} s simulated per second, telemetry at "
                f"{self.telemetry_factor:.0%} of its rates; use fewer vehicles or lower rates",
            )
        if factor >= RECOVERED_ABOVE and self.slow:
            self.slow = False
            return self._event("sim_clock_ok", "the simulator keeps real time again")
        return None

    def _event(self, name: str, message: str) -> dict[str, Any]:
        return {
            "event": name,
            "real_time_factor": round(self.real_time_factor, 3),
            "telemetry_factor": round(self.telemetry_factor, 3),
            "vehicles": self.vehicles,
            "message": message,
        }


class Simulator:
    """Simulated ArduCopters speaking MAVLink 2; use as a context manager or start()/stop().

    Vehicle k (system id k) is reached by the URL `connection_urls()[k - 1]`. Everything runs on one
    background thread; the methods here are safe to call from any other thread.

    `on_event(event)` is called (on the simulator thread) with a dict for what a user must know while
    it runs: `{"event": "sim_clock_slow", "real_time_factor": 0.24, "message": "..."}` when it falls
    behind real time, `sim_clock_ok` when it recovers. `events` keeps them too.
    """

    def __init__(self, config: SimConfig, on_event: Callable[[dict[str, Any]], None] | None = None):
        config.validate()
        self.config = config
        self.on_event = on_event
        self.events: list[dict[str, Any]] = []
        self.clock_monitor: ClockMonitor | None = None
        self.vehicles: dict[int, SimVehicle] = {}
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self.error: BaseException | None = None
        self.origin_lla, self.terrain = self._frames(config)
        self.log_dir: Path | None = None
        self.t0_mono = 0.0

    # -- frames ----------------------------------------------------------------------------------
    @staticmethod
    def _frames(config: SimConfig) -> tuple[tuple[float, float, float], Terrain]:
        world = config.world
        if world is None:
            lat = config.home_lat_deg if config.home_lat_deg is not None else DEFAULT_HOME_LLA[0]
            lon = config.home_lon_deg if config.home_lon_deg is not None else DEFAULT_HOME_LLA[1]
            alt = config.home_alt_m if config.home_alt_m is not None else DEFAULT_HOME_LLA[2]
            return (lat, lon, alt), Terrain(None, (0.0, 0.0, 0.0), 0.0)
        wlat, wlon, walt = (float(v) for v in world.origin_lla)
        shape = world.occupied.shape
        vox = float(world.voxel_m)
        if config.home_lat_deg is None or config.home_lon_deg is None:
            # Default home: the centre column of the world.
            lat, lon, _ = pymap3d.ned2geodetic(shape[0] * vox / 2, shape[1] * vox / 2, 0.0, wlat, wlon, walt)
        else:
            lat, lon = config.home_lat_deg, config.home_lon_deg
        origin = (float(lat), float(lon), walt)
        off = pymap3d.geodetic2ned(origin[0], origin[1], origin[2], wlat, wlon, walt)
        return origin, Terrain(world, (float(off[0]), float(off[1]), float(off[2])), 0.0)

    # -- life cycle -------------------------------------------------------------------------------
    def __enter__(self) -> Simulator:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def thread_id(self) -> int | None:
        """Native id of the simulator thread (for CPU accounting), None when not running."""
        return self._thread.native_id if self._thread is not None else None

    @property
    def running(self) -> bool:
        """True while the simulator thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Bind every vehicle's link, open the logs and start the simulator thread."""
        if self._thread is not None:
            raise SimError("simulator already started")
        cfg = self.config
        self.t0_mono = time.monotonic()
        t0_unix = time.time()
        stems: dict[int, Path | None] = {}
        if cfg.logs_dir is not None:
            self.log_dir = Path(cfg.logs_dir)
            try:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                num = _next_log_number(self.log_dir)
            except OSError as e:
                raise SimError(f"cannot create the log folder {self.log_dir}: {e.strerror}") from None
            for k in range(1, cfg.vehicles + 1):
                stems[k] = self.log_dir / f"{num:08d}-sys{k}"
        try:
            for k in range(1, cfg.vehicles + 1):
                v = SimVehicle(k, cfg, self.origin_lla, self.terrain, self.t0_mono, t0_unix, stems.get(k))
                self.vehicles[k] = v
                v.link.open()
        except BaseException:
            for v in self.vehicles.values():
                v.close()
            self.vehicles.clear()
            raise
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="lfscan-sim", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, close the sockets and the logs (idempotent)."""
        self._stop.set()
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self._thread = None
        with self._lock:
            for v in self.vehicles.values():
                v.close()
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    # -- the loop ---------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # noqa: BLE001 - kept for the caller (check_alive), not lost
            self.error = e
        finally:
            with self._cond:
                self._cond.notify_all()

    def _loop(self) -> None:
        dt = 1.0 / self.config.physics_rate_hz
        next_step = time.monotonic()
        vehicles = list(self.vehicles.values())
        monitor = self.clock_monitor = ClockMonitor(next_step, len(vehicles))
        sock_owner: dict[socket.socket, SimVehicle] = {}
        while not self._stop.is_set():
            now = time.monotonic()
            deadline = next_step
            for v in vehicles:
                t = v.next_telemetry()
                if t < deadline:
                    deadline = t
                t2 = v.link.next_deadline()
                if t2 is not None and t2 < deadline:
                    deadline = t2
                t3 = v.next_deferred()
                if t3 is not None and t3 < deadline:
                    deadline = t3
            sock_owner.clear()
            for v in vehicles:
                for s in v.link.sockets():
                    sock_owner[s] = v
            assert self._wake_r is not None
            watch = [*sock_owner, self._wake_r]
            timeout = max(0.0, deadline - now)
            try:
                readable, _, _ = select.select(watch, [], [], timeout)
            except (OSError, ValueError):
                readable = []  # a socket closed under us (client gone); the next turn rebuilds the list
            now = time.monotonic()
            with self._cond:
                for s in readable:
                    if s is self._wake_r:
                        try:
                            s.recv(64)
                        except OSError:
                            pass
                        continue
                    owner = sock_owner.get(s)
                    if owner is None:
                        continue
                    v = owner
                    v.clock.now = now
                    for chunk in v.link.read(s):
                        v.receive(now, chunk, s)
                    if v.link.new_peer:
                        # A heartbeat right away, so a new client knows the autopilot type before
                        # any other message (MAVSDK treats a system as GENERIC until then).
                        v.link.new_peer = False
                        v.greet(now)
                for v in vehicles:
                    v.clock.now = now
                    v.handle_due(now)
                    v.run_deferred(now)
                stepped = False
                while now >= next_step:
                    for v in vehicles:
                        v.step(next_step, dt)
                    next_step += dt
                    monitor.stepped(dt)
                    stepped = True
                    if now - next_step > 1.0:  # stalled (debugger, suspended): do not replay the gap
                        next_step = now + dt
                for v in vehicles:
                    v.send_due(now)
                    v.link.flush_due(now)
                    if stepped:
                        v.log_due(now)
                if stepped:
                    self._cond.notify_all()
            if now - monitor.window_start >= CLOCK_WINDOW_S:
                sent = sum(v.telemetry.sent for v in vehicles)
                event = monitor.observe(now, sent, sum(v.telemetry.missed for v in vehicles))
                if event is not None:
                    self._emit(event)

    def _emit(self, event: dict[str, Any]) -> None:
        event = {"time_unix_s": round(time.time(), 3), **event}
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

    @property
    def real_time_factor(self) -> float | None:
        """Simulated seconds per wall-clock second over the last window (None before the first)."""
        m = self.clock_monitor
        return None if m is None else m.real_time_factor

    # -- access for tests and tools ------------------------------------------------------------------
    def connection_urls(self) -> list[str]:
        """Client-side MAVSDK URLs, index k-1 for vehicle k (udpin://0.0.0.0:P or tcpout://H:P)."""
        if not self.vehicles:
            cfg = self.config
            return [
                f"udpin://0.0.0.0:{cfg.port_of(k)}"
                if cfg.transport == "udp"
                else f"tcpout://{cfg.tcp_host}:{cfg.port_of(k)}"
                for k in range(1, cfg.vehicles + 1)
            ]
        return [self.vehicles[k].link.url() for k in sorted(self.vehicles)]

    def _get(self, sysid: int) -> SimVehicle:
        v = self.vehicles.get(sysid)
        if v is None:
            raise SimError(
                f"no vehicle with system id {sysid} (have {sorted(self.vehicles) or 'none: not started'})"
            )
        return v

    def check_alive(self) -> None:
        """Raise SimError if the simulator thread died."""
        if self.error is not None:
            raise SimError(
                f"simulator thread failed: {type(self.error).__name__}: {self.error}"
            ) from self.error

    def vehicle(self, sysid: int) -> VehicleTruth:
        """The true state of vehicle `sysid` now."""
        v = self._get(sysid)
        with self._lock:
            return v.truth(time.monotonic())

    def wait_vehicle(
        self, sysid: int, predicate: Callable[[VehicleTruth], bool], timeout_s: float
    ) -> VehicleTruth:
        """Wait until predicate(truth) holds (checked after each physics step); SimError on timeout."""
        v = self._get(sysid)
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                self.check_alive()
                tr = v.truth(time.monotonic())
                if predicate(tr):
                    return tr
                left = end - time.monotonic()
                if left <= 0 or not self.running:
                    raise SimError(
                        f"vehicle {sysid}: condition not met within {timeout_s:.1f} s "
                        f"(mode {tr.mode_name}, armed {tr.armed}, height {tr.height_m:.1f} m)"
                    )
                self._cond.wait(min(left, 0.2))

    def home_lla(self, sysid: int) -> tuple[float, float, float]:
        """Home of vehicle `sysid`: (lat_deg, lon_deg, alt_m AMSL)."""
        return self._get(sysid).home_lla

    def log_paths(self, sysid: int) -> tuple[Path, Path] | None:
        """(DataFlash .BIN, ground-truth .jsonl) of vehicle `sysid`, None without logs."""
        return self._get(sysid).log_paths

    def link_stats(self, sysid: int) -> LinkStats:
        """A copy of the packet counters of vehicle `sysid`'s link."""
        v = self._get(sysid)
        with self._lock:
            return LinkStats(**vars(v.link.stats))

    def flush_logs(self) -> None:
        """Make every log record written so far readable from the files."""
        with self._lock:
            for v in self.vehicles.values():
                v.flush()

    # -- faults at run time ------------------------------------------------------------------------------
    def set_fault(self, sysid: int, **changes: float | None) -> FaultConfig:
        """Change link faults of one vehicle now, e.g. set_fault(2, packet_loss_pct=20, extra_latency_s=0.2)."""
        unknown = set(changes) - _FAULT_FIELDS
        if unknown:
            raise SimError(
                f"unknown fault field(s): {', '.join(sorted(unknown))} (known: {', '.join(sorted(_FAULT_FIELDS))})"
            )
        v = self._get(sysid)
        with self._lock:
            ap = v.autopilot
            f = FaultConfig(**{**vars(ap.fault), **changes})
            f.validate("fault")
            ap.fault = f
            v.link.faults.fault = f
            if (
                "outage_start_s" in changes or "outage_duration_s" in changes
            ) and f.outage_start_s is not None:
                if f.outage_duration_s > 0:
                    start = self.t0_mono + f.outage_start_s
                    v.link.faults.outages.append((start, start + f.outage_duration_s))
            if "battery_failure_at_s" in changes:
                ap.battery_failed = False  # a new failure time arms it again
            if "gps_loss_at_s" in changes:
                ap.gps_lost_until = None if not ap.gps_lost else ap.gps_lost_until
            return f

    def start_outage(self, sysid: int, duration_s: float) -> None:
        """Cut vehicle `sysid`'s link both ways from now for duration_s seconds."""
        if not duration_s > 0:
            raise SimError(f"outage duration must be > 0 s, got {duration_s}")
        v = self._get(sysid)
        with self._lock:
            v.link.faults.start_outage(time.monotonic(), duration_s)

    def fail_battery(self, sysid: int, capacity_frac: float) -> None:
        """Battery failure now: at most capacity_frac (0..1) of nominal charge is left."""
        if not 0.0 <= capacity_frac <= 1.0:
            raise SimError(f"capacity_frac must be in 0..1, got {capacity_frac}")
        v = self._get(sysid)
        with self._lock:
            v.clock.now = time.monotonic()
            v.autopilot.fail_battery(capacity_frac)

    def lose_gps(self, sysid: int, duration_s: float | None = None) -> None:
        """GPS fix lost now for duration_s seconds (None = for good); in flight the vehicle lands."""
        v = self._get(sysid)
        with self._lock:
            now = time.monotonic()
            v.clock.now = now
            v.autopilot.lose_gps(now, duration_s)


def _next_log_number(folder: Path) -> int:
    """ArduPilot numbers logs in LASTLOG.TXT; do the same so runs never overwrite each other."""
    last = folder / "LASTLOG.TXT"
    n = 0
    try:
        n = int(last.read_text().strip() or 0)
    except (FileNotFoundError, ValueError):
        n = 0
    n += 1
    last.write_text(f"{n}\n")
    return n
