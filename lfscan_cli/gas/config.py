"""`[gas]` config: sources, wind, turbulence, air state and the beam sensor (examples/plume.toml).

Frames: source positions are local metres from the world's origin (the min corner of voxel (0, 0, 0)),
`north_m` and `east_m`, and `height_m` above the ground of the world at that point (the top of the
column's terrain or obstacle; 0 m above the origin altitude when no world is given). The wind
direction is meteorological: the direction the wind blows FROM, degrees clockwise from north
(270 = a west wind that carries the plume east).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.errors import ConfigError

STABILITY_CLASSES = ("A", "B", "C", "D", "E", "F")

# Power-law wind profile exponents per Pasquill-Gifford class (US EPA ISC3 defaults, after Irwin 1979).
PROFILE_EXPONENT = {
    "rural": {"A": 0.07, "B": 0.07, "C": 0.10, "D": 0.15, "E": 0.35, "F": 0.55},
    "urban": {"A": 0.15, "B": 0.15, "C": 0.20, "D": 0.25, "E": 0.30, "F": 0.30},
}


@dataclass
class SourceConfig:
    """One point source of the plume (local frame of the world, see the module docstring)."""

    TABLE: ClassVar[str] = "gas.sources"

    north_m: float = setting(20.0, ge=-1e6, le=1e6)
    """Source position north of the world origin, metres."""
    east_m: float = setting(64.0, ge=-1e6, le=1e6)
    """Source position east of the world origin, metres."""
    height_m: float = setting(1.0, ge=0.0, le=500.0)
    """Release height above the ground at the source, metres."""
    rate_g_s: float = setting(1.0, gt=0.0, le=1e4)
    """Emission rate, grams per second."""

    def __post_init__(self) -> None:
        check(self)


@dataclass
class WindConfig:
    """Mean wind: speed at a reference height, power-law profile, direction, stability."""

    TABLE: ClassVar[str] = "gas.wind"

    speed_mps: float = setting(4.0, ge=0.1, le=50.0)
    """Mean wind speed at `reference_height_m`, metres per second (a Gaussian plume needs wind)."""
    reference_height_m: float = setting(10.0, ge=0.5, le=500.0)
    """Height above ground of `speed_mps`, metres."""
    from_deg: float = setting(270.0, ge=0.0, le=360.0)
    """Direction the wind blows from, degrees clockwise from north (meteorological)."""
    stability: Literal["A", "B", "C", "D", "E", "F"] = "D"
    """Pasquill-Gifford stability class, A (very unstable) .. F (very stable)."""
    terrain: Literal["rural", "urban"] = "rural"
    """Briggs dispersion coefficients for open country (rural) or a city (urban)."""
    profile_exponent: float | None = setting(None, ge=0.0, le=1.0)
    """Power-law exponent p of u(z) = speed (z / reference)^p; None = the class default (EPA ISC3)."""
    min_transport_height_m: float = setting(10.0, ge=0.5, le=500.0)
    """The plume is carried at the wind speed at max(source height, this), metres."""

    def __post_init__(self) -> None:
        check(self)

    @property
    def exponent(self) -> float:
        """The power-law exponent in use."""
        if self.profile_exponent is not None:
            return float(self.profile_exponent)
        return PROFILE_EXPONENT[self.terrain][self.stability]

    def speed_at(self, height_m):
        """Wind speed (m/s) at height(s) above ground by the power law; heights below 0.5 m count as 0.5 m."""
        import numpy as np

        z = np.maximum(np.asarray(height_m, dtype=np.float64), 0.5)
        return self.speed_mps * (z / self.reference_height_m) ** self.exponent


@dataclass
class TurbulenceConfig:
    """Seeded unsteadiness: plume meandering (wind direction wanders) and puffs (advected intermittency)."""

    TABLE: ClassVar[str] = "gas.turbulence"

    meander_deg: float = setting(0.0, ge=0.0, le=45.0)
    """Standard deviation of the wind direction's slow wander, degrees (0 = steady direction)."""
    meander_tau_s: float = setting(60.0, ge=1.0, le=1e5)
    """Correlation time of the wander (exponential autocorrelation), seconds."""
    puff_rel: float = setting(0.0, ge=0.0, le=3.0)
    """Relative standard deviation of the puff factor carried along the plume (0 = smooth plume)."""
    puff_length_m: float = setting(20.0, ge=0.5, le=1e4)
    """Correlation length of the puffs along the wind, metres."""

    def __post_init__(self) -> None:
        check(self)


@dataclass
class SensorConfig:
    """The open-path laser between leader and follower (TDLAS): rate, noise and detection floor."""

    TABLE: ClassVar[str] = "gas.sensor"

    rate_hz: float = setting(10.0, ge=0.01, le=1000.0)
    """Beams per second while flying."""
    noise_ppm_m: float = setting(1.0, ge=0.0, le=1e4)
    """Standard deviation of the additive noise, ppm*m."""
    noise_rel: float = setting(0.02, ge=0.0, le=1.0)
    """Standard deviation of the noise proportional to the reading (fraction of it)."""
    floor_ppm_m: float = setting(5.0, ge=0.0, le=1e4)
    """Detection floor: readings below it are reported as 0 ppm*m, ppm*m."""
    max_range_m: float = setting(100.0, ge=0.1, le=1e4)
    """Longest beam the sensor measures (retro-reflector range), metres."""

    def __post_init__(self) -> None:
        check(self)


@dataclass
class EpisodePlumeConfig:
    """`[gas.episode]`: the env draws a new seeded plume at every reset (to train a plume-aware policy).

    One source per episode: rate, wind speed, direction (uniform over 360 deg), stability class and
    release height drawn from the ranges; the source stands upwind of the world's centre (as a
    campaign is planned around where the release is), at `upwind_frac` of the grid's shorter
    horizontal edge along the wind and `crosswind_frac` across it. The draws come from the env's own
    counter-based streams (`env/rng.py`), so an episode's plume is fixed by the env seed.
    """

    TABLE: ClassVar[str] = "gas.episode"

    randomize: bool = False
    """True: every episode draws its own plume from the ranges below; False: the [gas] plume always."""
    rate_g_s: tuple[float, float] = setting((0.1, 5.0), gt=0.0, le=1e4)
    """Emission rate range (log-uniform), grams per second."""
    speed_mps: tuple[float, float] = setting((2.0, 8.0), ge=0.1, le=50.0)
    """Wind speed range at the reference height (uniform), metres per second."""
    stabilities: str = "CDE"
    """Pasquill-Gifford classes drawn from, equally likely (letters of A-F)."""
    height_m: tuple[float, float] = setting((0.5, 2.0), ge=0.0, le=500.0)
    """Release height above ground range (uniform), metres."""
    upwind_frac: tuple[float, float] = setting((0.25, 0.4), ge=0.0, le=1.0)
    """Source distance upwind of the world's centre, fraction of the shorter horizontal grid edge."""
    crosswind_frac: tuple[float, float] = setting((-0.15, 0.15), ge=-1.0, le=1.0)
    """Source offset across the wind from the centre line, fraction of the same edge."""

    def __post_init__(self) -> None:
        check(self)
        for name in ("rate_g_s", "speed_mps", "height_m", "upwind_frac", "crosswind_frac"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise invalid(self, name, f"must be [low, high] with low <= high, got [{lo:g}, {hi:g}]")
        if not self.stabilities or any(c not in STABILITY_CLASSES for c in self.stabilities):
            raise invalid(self, "stabilities", f"must be letters of A-F, got {self.stabilities!r}")


def _default_sources() -> tuple[SourceConfig, ...]:
    return (SourceConfig(),)


@dataclass
class GasConfig:
    """The `[gas]` table: the plume (sources, wind, turbulence), the air state, the sensor, env reward."""

    TABLE: ClassVar[str] = "gas"

    sources: tuple[SourceConfig, ...] = setting(default_factory=_default_sources)
    """Point sources, `[[gas.sources]]` tables."""
    wind: WindConfig = setting(default_factory=WindConfig)
    """Mean wind, `[gas.wind]`."""
    turbulence: TurbulenceConfig = setting(default_factory=TurbulenceConfig)
    """Meandering and puffs, `[gas.turbulence]`."""
    sensor: SensorConfig = setting(default_factory=SensorConfig)
    """Beam sensor, `[gas.sensor]`."""
    background_ppm: float = setting(1.9, ge=0.0, le=1e4)
    """Background methane mole fraction, ppm."""
    temperature_k: float = setting(288.15, ge=150.0, le=350.0)
    """Air temperature for the g/m3 -> ppm conversion, kelvin (not Celsius)."""
    pressure_pa: float = setting(101325.0, ge=1e4, le=1.2e5)
    """Air pressure for the g/m3 -> ppm conversion, pascal (not hPa)."""
    molar_mass_g_mol: float = setting(16.043, ge=1.0, le=500.0)
    """Molar mass of the gas (methane 16.043), grams per mole."""
    source_sigma_m: float = setting(0.5, ge=0.01, le=50.0)
    """Initial plume width at the source (virtual-source spread), metres."""
    seed: int = setting(0, ge=0, le=2**63 - 1)
    """Seed of the turbulence and the sensor noise."""
    r_gas_per_ppm_m: float = setting(0.0, ge=0.0, le=1e3)
    """Env reward per ppm*m of beam excess above background (0 = coverage reward only)."""
    r_gas_log: float = setting(0.0, ge=0.0, le=1e3)
    """Env reward per unit of log1p(excess / 5 ppm*m) on steps whose beam measured new voxels."""
    observe: bool = False
    """Env only: append the gas features to the `vec` observation (wind, beam excess, excess map)."""
    observe_frame: bool = False
    """Env only, with `observe`: 3 more features, the leader in the wind's frame (downwind and crosswind
    offset from the grid's centre / half its edge) and its height above the ground / grid height."""
    r_gas_found: float = setting(0.0, ge=0.0, le=1e4)
    """Env reward, once per episode, for the first beam whose excess reaches 5 ppm*m (the plume found)."""
    r_gas_high: float = setting(0.0, ge=0.0, le=1e4)
    """Env penalty per step times the leader's height above the ground / grid height, while no beam of
    the episode has reached 5 ppm*m (search low: ground-level plumes)."""
    episode: EpisodePlumeConfig = setting(default_factory=EpisodePlumeConfig)
    """Env only: a new plume every episode, `[gas.episode]`."""

    def __post_init__(self) -> None:
        check(self)
        if not self.sources:
            raise invalid(self, "sources", "must hold at least one source ([[gas.sources]])")
        if self.observe_frame and not self.observe:
            raise invalid(
                self, "observe_frame", "needs observe = true (the frame features follow the gas ones)"
            )

    @property
    def ppm_per_g_m3(self) -> float:
        """Mole fraction in ppm of 1 g/m3 of the gas at this temperature and pressure (ideal gas)."""
        r = 8.314462618  # J / (mol K)
        return r * self.temperature_k / (self.molar_mass_g_mol * self.pressure_pa) * 1e6


def gas_config_from_dict(table: dict[str, Any] | None, *, where: str = "gas") -> GasConfig:
    """GasConfig from the `[gas]` table of a parsed TOML document (unknown keys refused)."""
    from lfscan_cli.config import from_dict

    return from_dict(GasConfig, table or {}, where=where)


def load_gas_config(path: str | Path) -> GasConfig:
    """The `[gas]` table of a TOML file (a plume.toml or a training config); missing table -> ConfigError."""
    from lfscan_cli.config import load_toml

    doc = load_toml(path)
    if "gas" not in doc:
        raise ConfigError(f"{path} has no [gas] table (see examples/plume.toml)")
    return gas_config_from_dict(doc["gas"])
