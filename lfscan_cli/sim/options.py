"""The `lfscan sim` request: the command line's values as given, turned into one SimConfig.

The command parses nothing itself; text forms (`LAT,LON,ALT`, one value or one per vehicle,
`SYSID:START_S:DURATION_S`) are read here, so a Python caller gets the same checks and messages.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lfscan_cli.errors import ConfigError
from lfscan_cli.sim.config import FaultConfig, SimConfig


@dataclass
class SimOptions:
    """What `lfscan sim` was given (None = the simulator's default)."""

    vehicles: int = 2
    tcp: bool = False
    port_base: int | None = None
    host: str | None = None
    world: Path | None = None
    seed: int | None = None
    home: str | None = None
    """LAT,LON,ALT (degrees, degrees, metres AMSL)."""
    offset_m: list[str] = field(default_factory=list)
    """N,E in metres, one per vehicle in order."""
    response_delay_s: float = 0.0
    speed_m_s: float | None = None
    gps_warmup_s: float = 5.0
    wind_gust_m_s: float = 0.2
    loss_pct: str | None = None
    """Packet loss percent: one value for all vehicles or one per vehicle (comma-separated)."""
    latency_s: str | None = None
    jitter_s: str | None = None
    outage: list[str] = field(default_factory=list)
    """SYSID:START_S:DURATION_S."""
    battery_failure: list[str] = field(default_factory=list)
    """SYSID:AT_S:FRACTION_LEFT."""
    gps_loss: list[str] = field(default_factory=list)
    """SYSID:AT_S[:DURATION_S]."""
    fs_gcs_enable: int = 0
    fs_gcs_timeout_s: float = 5.0
    signing_key: bytes | None = None
    stream_unasked: bool = False
    logs: Path | None = Path("logs")
    """Log folder; None = no logs."""

    def to_config(self) -> SimConfig:
        """The SimConfig these options describe; ConfigError (one line, naming the option) if not."""
        if self.world is not None and self.seed is not None:
            raise ConfigError("give --world or --seed, not both")
        if self.vehicles < 1:
            raise ConfigError(f"--vehicles must be >= 1, got {self.vehicles}")
        n = self.vehicles
        w = None
        if self.world is not None:
            from lfscan_cli.world.grid import load_world

            w = load_world(self.world)
        elif self.seed is not None:
            from lfscan_cli.world.grid import WorldConfig, generate_world

            w = generate_world(WorldConfig(), self.seed)
        kw: dict = {}
        if self.home is not None:
            lat, lon, alt = floats(self.home, 3, "--home")
            kw.update(home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt)
        if self.port_base is not None:
            kw["tcp_port_base" if self.tcp else "udp_port_base"] = self.port_base
        if self.host is not None:
            kw["tcp_host" if self.tcp else "udp_host"] = self.host
        if self.speed_m_s is not None:
            kw["speed_m_s"] = self.speed_m_s
        return SimConfig(
            vehicles=n,
            transport="tcp" if self.tcp else "udp",
            offsets_m=tuple(tuple(floats(o, 2, "--offset-m")) for o in self.offset_m),  # type: ignore[arg-type]
            response_delay_s=self.response_delay_s,
            gps_warmup_s=self.gps_warmup_s,
            wind_gust_m_s=self.wind_gust_m_s,
            seed=self.seed or 0,
            logs_dir=None if self.logs is None else str(self.logs),
            world=w,
            faults=self._faults(),
            fs_gcs_enable=self.fs_gcs_enable,
            fs_gcs_timeout_s=self.fs_gcs_timeout_s,
            signing_key=self.signing_key,
            stream_unasked=self.stream_unasked,
            **kw,
        )

    def _faults(self) -> tuple[FaultConfig, ...]:
        n = self.vehicles
        faults = [FaultConfig() for _ in range(n)]
        for name, text in (
            ("packet_loss_pct", self.loss_pct),
            ("extra_latency_s", self.latency_s),
            ("jitter_s", self.jitter_s),
        ):
            vals = per_vehicle(text, n, "--" + name.replace("_", "-"))
            for f, v in zip(faults, vals or [], strict=False):
                setattr(f, name, v)
        for k, (start, dur) in timed(self.outage, n, "--outage", (2,)):
            faults[k - 1].outage_start_s, faults[k - 1].outage_duration_s = start, dur
        for k, (at, frac) in timed(self.battery_failure, n, "--battery-failure", (2,)):
            faults[k - 1].battery_failure_at_s, faults[k - 1].capacity_after_frac = at, frac
        for k, vals in timed(self.gps_loss, n, "--gps-loss", (1, 2)):
            faults[k - 1].gps_loss_at_s = vals[0]
            faults[k - 1].gps_loss_duration_s = vals[1] if len(vals) > 1 else None
        return tuple(faults)


def floats(text: str, n: int | None, what: str) -> list[float]:
    """Comma-separated numbers (exactly n of them unless n is None)."""
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{what}: expected {n} numbers, got {text!r}")
    return vals


def per_vehicle(text: str | None, vehicles: int, what: str) -> list[float] | None:
    """One value for all vehicles or one per vehicle (comma-separated)."""
    if text is None:
        return None
    vals = floats(text, None, what)
    if len(vals) == 1:
        return vals * vehicles
    if len(vals) != vehicles:
        raise ConfigError(f"{what}: give one value or {vehicles} (one per vehicle), got {text!r}")
    return vals


def timed(
    specs: list[str], vehicles: int, what: str, sizes: tuple[int, ...]
) -> list[tuple[int, list[float]]]:
    """SYSID:A:B[:C] specs: the system id and its numbers."""
    out = []
    for s in specs:
        parts = s.split(":")
        try:
            k = int(parts[0])
            vals = [float(x) for x in parts[1:]]
        except (ValueError, IndexError):
            raise ConfigError(f"{what}: expected SYSID:{':'.join(['X'] * sizes[0])}, got {s!r}") from None
        if len(vals) not in sizes:
            raise ConfigError(
                f"{what}: expected SYSID followed by {' or '.join(map(str, sizes))} numbers, got {s!r}"
            )
        if not 1 <= k <= vehicles:
            raise ConfigError(f"{what}: system id {k} is not one of the {vehicles} vehicles")
        out.append((k, vals))
    return out
