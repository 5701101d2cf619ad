"""How a flight is flown: `FlightConfig` (the `[flight]` table), every field with its allowed range.

Written in the project's config convention (lfscan_cli/config.py): a value outside its range (NaN
and infinities included) is a one-line ConfigFieldError naming the key and the range
(`flight.follower_rate_hz must be ... in [14, 200], got 1e+09`), raised when the config is built,
before anything connects or arms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from lfscan_cli.config import check, invalid, setting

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


@dataclass
class FlightConfig:
    """How the pair is flown (times in seconds, distances in metres)."""

    TABLE: ClassVar[str] = "flight"

    max_steps: int = setting(40, ge=1, le=1_000_000)
    """Mission steps before both return (the policy's own step limit also applies)."""
    follower_mode: Literal["mirror", "predictive"] = "predictive"
    """mirror: leader position + offset (the paper); predictive: feed forward the leader's command."""
    follower_rate_hz: float = setting(20.0, ge=14.0, le=200.0)
    """Follower loop tick rate (at least 14 Hz, the paper's); it also runs on every leader position received."""
    stream_rate_hz: float = setting(20.0, ge=1.0, le=100.0)
    """GLOBAL_POSITION_INT rate requested from both vehicles, Hz."""
    start_agl_vox: int = setting(1, ge=0, le=1000)
    """Start altitude: this many voxels above the higher of the two launch columns' tops."""
    arrive_tolerance_m: float = setting(1.0, ge=0.01, le=100.0)
    """A vehicle has reached its target within this distance (capped at 0.3 voxel)..."""
    arrive_speed_m_s: float = setting(0.5, ge=0.01, le=50.0)
    """...and below this speed."""
    step_timeout_s: float = setting(30.0, ge=0.1, le=3600.0)
    """A step whose targets are not reached in this time ends the mission (error)."""
    resend_s: float = setting(0.5, ge=0.05, le=60.0)
    """The leader's target is re-sent this often until reached (lossy links)."""
    link_loss_s: float = setting(2.0, ge=0.1, le=600.0)
    """No telemetry for this long counts as link loss: the other vehicle holds."""
    link_timeout_s: float = setting(10.0, ge=0.1, le=3600.0)
    """Link loss longer than this ends the mission: both return to launch."""
    battery_start_min_frac: float = setting(0.5, ge=0.0, le=1.0)
    """Pre-flight: both batteries must report at least this charge."""
    battery_reserve_frac: float = setting(0.3, ge=0.0, le=1.0)
    """Both return when a battery falls below this plus the estimated charge needed to get home."""
    rtl_stagger_m: float | None = setting(None, ge=0.5, le=100.0)
    """Vertical separation of the two return altitudes; None = one voxel (both must fit in the world)."""
    connect_timeout_s: float = setting(20.0, ge=0.1, le=600.0)
    """Time allowed to hear each vehicle's first heartbeat."""
    preflight_timeout_s: float = setting(120.0, ge=0.1, le=3600.0)
    """Time allowed for GPS fix, EKF, home and pre-arm checks to pass (ArduPilot SITL: ~45 s cold)."""
    takeoff_timeout_s: float = setting(60.0, ge=0.1, le=3600.0)
    """Time allowed for both to reach the start altitude."""
    land_timeout_s: float = setting(240.0, ge=0.1, le=7200.0)
    """After RTL, time allowed for both to land and disarm."""
    home_max_outside_m: float = setting(0.0, ge=0.0, le=100_000.0)
    """How far outside the grid's horizontal extent a home may be (0 = must be inside)."""
    seed: int = setting(0, ge=0, le=2**62)
    """Seed of the fallback choice when the shield refuses the policy's action."""

    def __post_init__(self) -> None:
        check(self)
        if self.link_timeout_s < self.link_loss_s:
            raise invalid(
                self,
                "link_timeout_s",
                f"must be >= link_loss_s ({self.link_loss_s:g}), got {self.link_timeout_s:g}",
            )

    def validate(self) -> None:
        """Check again (after fields were assigned); ConfigError naming the key and its range."""
        self.__post_init__()
