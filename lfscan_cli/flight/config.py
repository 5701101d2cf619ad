"""How a flight is flown: `FlightConfig` (the `[flight]` table), every field with its allowed range.

A value outside its range (NaN and infinities included) is a one-line ConfigError naming the key and
the range, raised before anything connects or arms.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from lfscan_cli.errors import ConfigError

FOLLOWER_MODES = ("mirror", "predictive")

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


def check_ranges(obj: Any, ranges: dict[str, tuple[float, float]], where: str) -> None:
    """ConfigError unless every field named in `ranges` is a finite number in [lo, hi] (None allowed
    for optional fields); the message names `where.key` and the range."""
    for name, (lo, hi) in ranges.items():
        v = getattr(obj, name)
        if v is None and _optional(obj, name):
            continue
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi
        if not ok:
            raise ConfigError(f"{where}.{name} must be a number in {lo:g}..{hi:g}, got {v!r}")


def _optional(obj: Any, name: str) -> bool:
    f = next(f for f in dataclasses.fields(obj) if f.name == name)
    return "None" in str(f.type)


@dataclass
class FlightConfig:
    """How the pair is flown (times in seconds, distances in metres)."""

    max_steps: int = 40
    """Mission steps before both return (the policy's own step limit also applies)."""
    follower_mode: Literal["mirror", "predictive"] = "predictive"
    """mirror: leader position + offset (the paper); predictive: feed forward the leader's command."""
    follower_rate_hz: float = 20.0
    """Follower loop tick rate (at least 14 Hz); it also runs on every leader position received."""
    stream_rate_hz: float = 20.0
    """GLOBAL_POSITION_INT rate requested from both vehicles, Hz."""
    start_agl_vox: int = 1
    """Start altitude: this many voxels above the higher of the two launch columns' tops."""
    arrive_tolerance_m: float = 1.0
    """A vehicle has reached its target within this distance (capped at 0.3 voxel)..."""
    arrive_speed_m_s: float = 0.5
    """...and below this speed."""
    step_timeout_s: float = 30.0
    """A step whose targets are not reached in this time ends the mission (error)."""
    resend_s: float = 0.5
    """The leader's target is re-sent this often until reached (lossy links)."""
    link_loss_s: float = 2.0
    """No telemetry for this long counts as link loss: the other vehicle holds."""
    link_timeout_s: float = 10.0
    """Link loss longer than this ends the mission: both return to launch."""
    battery_start_min_frac: float = 0.5
    """Pre-flight: both batteries must report at least this charge."""
    battery_reserve_frac: float = 0.3
    """Both return when a battery falls below this plus the estimated charge needed to get home."""
    rtl_stagger_m: float | None = None
    """Vertical separation of the two return altitudes; None = one voxel (both must stay inside the world)."""
    connect_timeout_s: float = 20.0
    """Time allowed to hear each vehicle's first heartbeat."""
    preflight_timeout_s: float = 120.0
    """Time allowed for GPS fix, EKF, home and pre-arm checks to pass (ArduPilot SITL: ~45 s cold)."""
    takeoff_timeout_s: float = 60.0
    """Time allowed for both to reach the start altitude."""
    land_timeout_s: float = 240.0
    """After RTL, time allowed for both to land and disarm."""
    home_max_outside_m: float = 0.0
    """How far outside the grid's horizontal extent a home may be (0 = must be inside)."""
    seed: int = 0
    """Seed of the fallback choice when the shield refuses the policy's action."""

    RANGES = {
        "max_steps": (1, 1_000_000),
        "follower_rate_hz": (14.0, 200.0),
        "stream_rate_hz": (1.0, 100.0),
        "start_agl_vox": (0, 1000),
        "arrive_tolerance_m": (0.01, 100.0),
        "arrive_speed_m_s": (0.01, 50.0),
        "step_timeout_s": (0.1, 3600.0),
        "resend_s": (0.05, 60.0),
        "link_loss_s": (0.1, 600.0),
        "link_timeout_s": (0.1, 3600.0),
        "battery_start_min_frac": (0.0, 1.0),
        "battery_reserve_frac": (0.0, 1.0),
        "rtl_stagger_m": (0.5, 100.0),
        "connect_timeout_s": (0.1, 600.0),
        "preflight_timeout_s": (0.1, 3600.0),
        "takeoff_timeout_s": (0.1, 3600.0),
        "land_timeout_s": (0.1, 7200.0),
        "home_max_outside_m": (0.0, 100_000.0),
        "seed": (0, 2**63 - 1),
    }
    """Allowed range of each numeric field (inclusive)."""

    def validate(self) -> None:
        """Raise ConfigError on values no flight can use (checked before anything connects or arms)."""
        for name in ("max_steps", "start_agl_vox", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                lo, hi = self.RANGES[name]
                raise ConfigError(f"flight.{name} must be a whole number in {lo:g}..{hi:g}, got {v!r}")
        if self.follower_mode not in FOLLOWER_MODES:
            raise ConfigError(
                f"flight.follower_mode must be one of {', '.join(FOLLOWER_MODES)}, got {self.follower_mode!r}"
            )
        check_ranges(self, self.RANGES, "flight")
        if self.link_timeout_s < self.link_loss_s:
            raise ConfigError(
                f"flight.link_timeout_s ({self.link_timeout_s:g}) must be >= flight.link_loss_s ({self.link_loss_s:g})"
            )
