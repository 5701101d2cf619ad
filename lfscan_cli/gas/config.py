"""`[gas]` config: sources, wind, turbulence, air state and the beam sensor (examples/plume.toml).

Frames: source positions are local metres from the world's origin (the min corner of voxel (0, 0, 0)),
`north_m` and `east_m`, and `height_m` above the ground of the world at that point (the top of the
column's terrain or obstacle; 0 m above the origin altitude when no world is given). The wind
direction is meteorological: the direction the wind blows FROM, degrees clockwise from north
(270 = a west wind that carries the plume east).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from lfscan_cli.errors import ConfigError

STABILITY_CLASSES = ("A", "B", "C", "D", "E", "F")

# Power-law wind profile exponents per Pasquill-Gifford class (US EPA ISC3 defaults, after Irwin 1979).
PROFILE_EXPONENT = {
    "rural": {"A": 0.07, "B": 0.07, "C": 0.10, "D": 0.15, "E": 0.35, "F": 0.55},
    "urban": {"A": 0.15, "B": 0.15, "C": 0.20, "D": 0.25, "E": 0.30, "F": 0.30},
}


def _finite(obj: Any, names: tuple[str, ...]) -> None:
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, int | float) and math.isfinite(v)):
            raise ValueError(f"{n} must be a finite number, got {v!r}")


@dataclass
class SourceConfig:
    """One point source of the plume (local frame of the world, see the module docstring)."""

    north_m: float = 20.0
    """Source position north of the world origin, metres."""
    east_m: float = 64.0
    """Source position east of the world origin, metres."""
    height_m: float = 1.0
    """Release height above the ground at the source, metres."""
    rate_g_s: float = 1.0
    """Emission rate, grams per second."""

    def __post_init__(self) -> None:
        _finite(self, ("north_m", "east_m", "height_m", "rate_g_s"))
        if self.height_m < 0:
            raise ValueError(f"height_m must be >= 0, got {self.height_m}")
        if not 0 < self.rate_g_s <= 1e4:
            raise ValueError(f"rate_g_s must be in (0, 1e4], got {self.rate_g_s}")


@dataclass
class WindConfig:
    """Mean wind: speed at a reference height, power-law profile, direction, stability."""

    speed_mps: float = 4.0
    """Mean wind speed at `reference_height_m`, metres per second."""
    reference_height_m: float = 10.0
    """Height above ground of `speed_mps`, metres."""
    from_deg: float = 270.0
    """Direction the wind blows from, degrees clockwise from north (meteorological)."""
    stability: Literal["A", "B", "C", "D", "E", "F"] = "D"
    """Pasquill-Gifford stability class, A (very unstable) .. F (very stable)."""
    terrain: Literal["rural", "urban"] = "rural"
    """Briggs dispersion coefficients for open country (rural) or a city (urban)."""
    profile_exponent: float | None = None
    """Power-law exponent p of u(z) = speed (z / reference)^p; None = the class default (EPA ISC3)."""
    min_transport_height_m: float = 10.0
    """The plume is carried at the wind speed at max(source height, this), metres."""

    def __post_init__(self) -> None:
        _finite(self, ("speed_mps", "reference_height_m", "from_deg", "min_transport_height_m"))
        if not 0.1 <= self.speed_mps <= 50.0:
            raise ValueError(
                f"speed_mps must be in [0.1, 50] (a Gaussian plume needs wind), got {self.speed_mps}"
            )
        if not 0.5 <= self.reference_height_m <= 500.0:
            raise ValueError(f"reference_height_m must be in [0.5, 500], got {self.reference_height_m}")
        if not 0.0 <= self.from_deg <= 360.0:
            raise ValueError(f"from_deg must be in [0, 360], got {self.from_deg}")
        if self.profile_exponent is not None:
            _finite(self, ("profile_exponent",))
            if not 0.0 <= self.profile_exponent <= 1.0:
                raise ValueError(f"profile_exponent must be in [0, 1], got {self.profile_exponent}")
        if not 0.5 <= self.min_transport_height_m <= 500.0:
            raise ValueError(
                f"min_transport_height_m must be in [0.5, 500], got {self.min_transport_height_m}"
            )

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

    meander_deg: float = 0.0
    """Standard deviation of the wind direction's slow wander, degrees (0 = steady direction)."""
    meander_tau_s: float = 60.0
    """Correlation time of the wander (exponential autocorrelation), seconds."""
    puff_rel: float = 0.0
    """Relative standard deviation of the puff factor carried along the plume (0 = smooth plume)."""
    puff_length_m: float = 20.0
    """Correlation length of the puffs along the wind, metres."""

    def __post_init__(self) -> None:
        _finite(self, ("meander_deg", "meander_tau_s", "puff_rel", "puff_length_m"))
        if not 0.0 <= self.meander_deg <= 45.0:
            raise ValueError(f"meander_deg must be in [0, 45], got {self.meander_deg}")
        if not 1.0 <= self.meander_tau_s <= 1e5:
            raise ValueError(f"meander_tau_s must be in [1, 1e5], got {self.meander_tau_s}")
        if not 0.0 <= self.puff_rel <= 3.0:
            raise ValueError(f"puff_rel must be in [0, 3], got {self.puff_rel}")
        if not 0.5 <= self.puff_length_m <= 1e4:
            raise ValueError(f"puff_length_m must be in [0.5, 1e4], got {self.puff_length_m}")


@dataclass
class SensorConfig:
    """The open-path laser between leader and follower (TDLAS): rate, noise and detection floor."""

    rate_hz: float = 10.0
    """Beams per second while flying."""
    noise_ppm_m: float = 1.0
    """Standard deviation of the additive noise, ppm*m."""
    noise_rel: float = 0.02
    """Standard deviation of the noise proportional to the reading (fraction of it)."""
    floor_ppm_m: float = 5.0
    """Detection floor: readings below it are reported as 0 ppm*m, ppm*m."""
    max_range_m: float = 100.0
    """Longest beam the sensor measures (retro-reflector range), metres."""

    def __post_init__(self) -> None:
        _finite(self, ("rate_hz", "noise_ppm_m", "noise_rel", "floor_ppm_m", "max_range_m"))
        if not 0.01 <= self.rate_hz <= 1000.0:
            raise ValueError(f"rate_hz must be in [0.01, 1000], got {self.rate_hz}")
        for n in ("noise_ppm_m", "noise_rel", "floor_ppm_m"):
            if getattr(self, n) < 0:
                raise ValueError(f"{n} must be >= 0, got {getattr(self, n)}")
        if self.noise_rel > 1.0:
            raise ValueError(f"noise_rel must be at most 1, got {self.noise_rel}")
        if not 0.1 <= self.max_range_m <= 1e4:
            raise ValueError(f"max_range_m must be in [0.1, 1e4], got {self.max_range_m}")


@dataclass
class GasConfig:
    """The `[gas]` table: the plume (sources, wind, turbulence), the air state, the sensor, env reward."""

    sources: tuple[SourceConfig, ...] = (SourceConfig(),)
    """Point sources, `[[gas.sources]]` tables."""
    wind: WindConfig = field(default_factory=WindConfig)
    """Mean wind, `[gas.wind]`."""
    turbulence: TurbulenceConfig = field(default_factory=TurbulenceConfig)
    """Meandering and puffs, `[gas.turbulence]`."""
    sensor: SensorConfig = field(default_factory=SensorConfig)
    """Beam sensor, `[gas.sensor]`."""
    background_ppm: float = 1.9
    """Background methane mole fraction, ppm."""
    temperature_k: float = 288.15
    """Air temperature for the g/m3 -> ppm conversion, kelvin."""
    pressure_pa: float = 101325.0
    """Air pressure for the g/m3 -> ppm conversion, pascal."""
    molar_mass_g_mol: float = 16.043
    """Molar mass of the gas (methane 16.043), grams per mole."""
    source_sigma_m: float = 0.5
    """Initial plume width at the source (virtual-source spread), metres."""
    seed: int = 0
    """Seed of the turbulence and the sensor noise."""
    r_gas_per_ppm_m: float = 0.0
    """Env reward per ppm*m of beam excess above background (0 = coverage reward only)."""

    def __post_init__(self) -> None:
        self.sources = tuple(self.sources)
        if not self.sources:
            raise ValueError("give at least one source ([[gas.sources]])")
        _finite(
            self,
            (
                "background_ppm",
                "temperature_k",
                "pressure_pa",
                "molar_mass_g_mol",
                "source_sigma_m",
                "r_gas_per_ppm_m",
            ),
        )
        if not 0.0 <= self.background_ppm <= 1e4:
            raise ValueError(f"background_ppm must be in [0, 1e4], got {self.background_ppm}")
        if not 150.0 <= self.temperature_k <= 350.0:
            raise ValueError(
                f"temperature_k must be in [150, 350] (kelvin, not Celsius), got {self.temperature_k}"
            )
        if not 1e4 <= self.pressure_pa <= 1.2e5:
            raise ValueError(f"pressure_pa must be in [1e4, 1.2e5] (pascal, not hPa), got {self.pressure_pa}")
        if not 1.0 <= self.molar_mass_g_mol <= 500.0:
            raise ValueError(f"molar_mass_g_mol must be in [1, 500], got {self.molar_mass_g_mol}")
        if not 0.01 <= self.source_sigma_m <= 50.0:
            raise ValueError(f"source_sigma_m must be in [0.01, 50], got {self.source_sigma_m}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.r_gas_per_ppm_m < 0:
            raise ValueError(f"r_gas_per_ppm_m must be >= 0, got {self.r_gas_per_ppm_m}")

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
