"""Beams while flying: sample both vehicles at the sensor's rate and append to the run's beams.csv.

`GasRecorder(config, world, run_dir)` owns a thread that, every 1 / `sensor.rate_hz` seconds, asks
`states()` for the leader's and the follower's latest telemetry (objects with `lat_deg`, `lon_deg`,
`alt_m` AMSL, `vn_m_s`, `ve_m_s`, `vd_m_s` and `t_position_unix_s`, as the flight link's
VehicleState), carries each position forward to the sample time with its velocity (telemetry is up
to one update old), and measures the simulated beam between them at that UNIX time (the plume's
clock): the exact path integral with the sensor model, only when the line of sight is clear. Each
beam is appended and flushed at once, so a flight that ends any way leaves every beam measured.
Positions older than `max_age_s` are not used (a silent link measures nothing). Only while both
vehicles report armed (from arming for take-off to the disarm after landing: "during flight") is a
beam measured; samples on the ground are counted as `on_ground`, not written (hundreds of identical
beams at the launch point would otherwise weigh on the reconstruction). A state without an `armed`
attribute counts as armed.

The site's met station is simulated too: once a second, armed or not, the plume's wind (its mean and
meander) as a station reads it (`windfile.simulated_station`: gusts of a few degrees, 10 % on the
speed) is appended to the run's wind.csv, the record `lfscan gas flux RUN` then uses.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.gas.beams import BeamSimulator
from lfscan_cli.gas.beamsfile import BeamsWriter
from lfscan_cli.gas.config import GasConfig
from lfscan_cli.gas.plume import Plume
from lfscan_cli.gas.windfile import WindWriter, simulated_station


class GasRecorder:
    """Simulated open-path laser on a flying pair (see the module docstring)."""

    def __init__(
        self,
        config: GasConfig,
        world,
        run_dir: str | Path,
        *,
        max_age_s: float = 1.0,
        noise_stream: int = 0,
    ) -> None:
        """`noise_stream`: the sensor noise's stream (a campaign's sortie number - 1, so sorties differ)."""
        self.config = config
        self.world = world
        self.path = Path(run_dir) / "beams.csv"
        self.wind_path = Path(run_dir) / "wind.csv"
        self.plume = Plume(config, world)
        self.sim = BeamSimulator(self.plume, world, noise_stream=noise_stream)
        self._station_rng = np.random.default_rng([config.seed, 0x57A7, noise_stream])
        self.wind_readings = 0
        self.max_age_s = max_age_s
        self.period_s = 1.0 / config.sensor.rate_hz
        self.samples = 0
        self.beams = 0
        self.blocked = 0
        self.stale = 0
        self.on_ground = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: BeamsWriter | None = None
        self._wind: WindWriter | None = None

    def start(self, states: Callable[[], tuple[Any, Any]]) -> None:
        """Start sampling; `states()` returns (leader_state, follower_state)."""
        self._writer = BeamsWriter(self.path)
        self._wind = WindWriter(self.wind_path)
        self._thread = threading.Thread(target=self._run, args=(states,), name="gas-beams", daemon=True)
        self._thread.start()

    def stop(self) -> dict[str, Any]:
        """Stop, close the file, and return what was recorded (for the flight's summary)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._writer is not None:
            self._writer.close()
        if self._wind is not None:
            self._wind.close()
        return {
            "beams_file": str(self.path),
            "beams": self.beams,
            "wind_file": str(self.wind_path),
            "wind_readings": self.wind_readings,
            "samples": self.samples,
            "blocked_or_out_of_range": self.blocked,
            "stale_positions": self.stale,
            "on_ground": self.on_ground,
            "rate_hz": self.config.sensor.rate_hz,
            "error": self.error,
        }

    def _local(self, s: Any, t: float) -> np.ndarray | None:
        vals = (s.lat_deg, s.lon_deg, s.alt_m)
        if not all(isinstance(v, float | int) and math.isfinite(v) for v in vals):
            return None
        if t - s.t_position_unix_s > self.max_age_s:
            return None
        n, e, d = self.world.lla_to_ned(s.lat_deg, s.lon_deg, s.alt_m)
        p = np.array([float(n), float(e), -float(d)])
        dt = max(t - s.t_position_unix_s, 0.0)
        v = np.array([s.vn_m_s, s.ve_m_s, -s.vd_m_s], dtype=np.float64)
        if np.all(np.isfinite(v)):
            p = p + v * dt
        return p

    def _run(self, states: Callable[[], tuple[Any, Any]]) -> None:
        import pymap3d

        lat0, lon0, alt0 = self.world.origin_lla
        next_t = time.monotonic()
        next_wind_t = 0.0
        while not self._stop.is_set():
            next_t += self.period_s
            delay = next_t - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            try:
                t = time.time()
                # The schedule follows the samples' real times: a sample taken late (a busy machine, the
                # thread descheduled after its wait) is followed by the next one a full period later,
                # never in a burst (catching up put two samples 3 ms apart: a flaky test).
                next_t = max(next_t, time.monotonic())
                if t >= next_wind_t:
                    r = simulated_station(self.plume, np.array([t]), self._station_rng)
                    assert self._wind is not None
                    self._wind.write(t, float(r.from_deg[0]), float(r.speed_mps[0]))
                    self.wind_readings += 1
                    next_wind_t = t + 1.0
                lead, fol = states()
                a, b = self._local(lead, t), self._local(fol, t)
                self.samples += 1
                if not (getattr(lead, "armed", True) and getattr(fol, "armed", True)):
                    self.on_ground += 1
                    continue
                if a is None or b is None:
                    self.stale += 1
                    continue
                y, ok = self.sim.measure(np.array([t]), a[None], b[None])
                if not ok[0]:
                    self.blocked += 1
                    continue
                la = pymap3d.ned2geodetic(a[0], a[1], -a[2], lat0, lon0, alt0)
                fo = pymap3d.ned2geodetic(b[0], b[1], -b[2], lat0, lon0, alt0)
                assert self._writer is not None
                self._writer.write([t], [la], [fo], y)
                self.beams += 1
            except Exception as e:  # noqa: BLE001 - the recorder must never take the flight down
                self.error = f"{type(e).__name__}: {e}"
                return
