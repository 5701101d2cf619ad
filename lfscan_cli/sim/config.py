"""Configuration of the embedded copter simulator: vehicles, links, physics, faults, logs."""

from __future__ import annotations

import ipaddress
import math
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from lfscan_cli.config import ConfigFieldError, check, setting
from lfscan_cli.errors import SimError

# ArduPilot SITL's default home (CMAC, Canberra Model Aircraft Club).
DEFAULT_HOME_LLA = (-35.363261, 149.165230, 584.0)

# Telemetry streamed without being asked, in Hz (0 = only on request). Message names as in MAVLink.
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "GLOBAL_POSITION_INT": 14.0,
    "LOCAL_POSITION_NED": 4.0,
    "ATTITUDE": 10.0,
    "SYS_STATUS": 2.0,
    "BATTERY_STATUS": 1.0,
    "GPS_RAW_INT": 4.0,
    "EXTENDED_SYS_STATE": 2.0,
    "POSITION_TARGET_GLOBAL_INT": 4.0,
    "VFR_HUD": 4.0,
    "EKF_STATUS_REPORT": 1.0,
    "HOME_POSITION": 0.2,
    "SYSTEM_TIME": 1.0,
}


class SimConfigError(ConfigFieldError, SimError):
    """A simulator setting out of its range: names the key and the range (a ConfigError and a SimError)."""


RATE_MAX_HZ = 50.0
"""Highest configurable stream rate (ArduPilot's SRx_* parameters stop at 50 Hz)."""


@dataclass
class FaultConfig:
    """Faults of one vehicle and its link; times count from the simulator start."""

    TABLE: ClassVar[str] = "fault"

    packet_loss_pct: float = setting(0.0, ge=0.0, le=100.0)
    """Share of packets dropped in each direction, percent (0..100)."""
    extra_latency_s: float = setting(0.0, ge=0.0, le=60.0)
    """Delay added to every packet in each direction, seconds (one-way)."""
    jitter_s: float = setting(0.0, ge=0.0, le=60.0)
    """Extra random delay per packet, uniform in [0, jitter_s], seconds (may reorder packets)."""
    outage_start_s: float | None = setting(None, ge=0.0, le=1e7)
    """Start of a full link outage (no packet either way), seconds after start; None = none."""
    outage_duration_s: float = setting(0.0, ge=0.0, le=1e7)
    """Length of that outage, seconds."""
    battery_failure_at_s: float | None = setting(None, ge=0.0, le=1e7)
    """When the battery loses capacity, seconds after start; None = never."""
    capacity_after_frac: float = setting(0.3, ge=0.0, le=1.0)
    """Battery charge left after the failure, as a fraction of the nominal capacity (0..1)."""
    gps_loss_at_s: float | None = setting(None, ge=0.0, le=1e7)
    """When GPS fix is lost, seconds after start; None = never."""
    gps_loss_duration_s: float | None = setting(None, ge=0.0, le=1e7)
    """How long GPS stays lost, seconds; None = for the rest of the run."""

    def validate(self, where: str = "fault") -> None:
        """Raise SimConfigError (a SimError) for a value of the wrong type, NaN/inf or out of its range."""
        _checked(self, where)


@dataclass
class SimConfig:
    """Everything the simulator needs; defaults behave like ArduCopter SITL with two copters.

    Built with the project's config convention (`lfscan_cli.config`): each number has its range
    beside it, checked when the object is made and again by `validate()` (fields may be changed).
    """

    TABLE: ClassVar[str] = "sim"

    vehicles: int = setting(2, ge=1, le=250)
    """Number of copters; vehicle k has MAVLink system id k."""
    home_lat_deg: float | None = setting(None, ge=-90.0, le=90.0)
    """Latitude of the reference home (vehicle offsets are from it), degrees; None = world centre or CMAC."""
    home_lon_deg: float | None = setting(None, ge=-180.0, le=180.0)
    """Longitude of the reference home, degrees."""
    home_alt_m: float | None = setting(None, ge=-500.0, le=10000.0)
    """Ground altitude AMSL at home, metres; with a world the ground comes from the terrain."""
    offsets_m: tuple[tuple[float, float], ...] = setting((), ge=-100_000.0, le=100_000.0)
    """Per-vehicle home offset (north_m, east_m) from the reference home; missing ones: 5 m east steps."""
    transport: Literal["udp", "tcp"] = "udp"
    """udp: vehicle k sends to udp_host:udp_port_base+k-1; tcp: vehicle k listens on tcp_port_base+step*(k-1)."""
    udp_host: str = "127.0.0.1"
    """Where the UDP vehicles send (the client listens there with udpin://)."""
    udp_port_base: int = setting(14540, ge=1, le=65535)
    """UDP port of vehicle 1; vehicle k uses base + k - 1."""
    tcp_host: str = "127.0.0.1"
    """Address the TCP servers bind to."""
    tcp_port_base: int = setting(5760, ge=1, le=65535)
    """TCP port of vehicle 1."""
    tcp_port_step: int = setting(10, ge=1, le=1000)
    """TCP port step between vehicles (ArduPilot SITL instances: 10)."""
    speed_m_s: float = setting(5.0, gt=0.0, le=50.0)
    """Horizontal speed limit in GUIDED/RTL (WPNAV_SPEED), m/s."""
    speed_up_m_s: float = setting(2.5, gt=0.0, le=20.0)
    """Climb speed limit (WPNAV_SPEED_UP), m/s."""
    speed_down_m_s: float = setting(1.5, gt=0.0, le=20.0)
    """Descent speed limit (WPNAV_SPEED_DN), m/s."""
    accel_m_s2: float = setting(2.5, gt=0.0, le=20.0)
    """Horizontal acceleration limit (WPNAV_ACCEL), m/s^2."""
    accel_z_m_s2: float = setting(1.0, gt=0.0, le=20.0)
    """Vertical acceleration limit (WPNAV_ACCEL_Z), m/s^2."""
    pos_gain_xy: float = setting(1.0, gt=0.0, le=10.0)
    """Horizontal position controller P gain (PSC_POSXY_P), 1/s; higher converges faster."""
    pos_gain_z: float = setting(1.0, gt=0.0, le=10.0)
    """Vertical position controller P gain (PSC_POSZ_P), 1/s."""
    land_speed_m_s: float = setting(0.5, gt=0.0, le=10.0)
    """Final descent speed in LAND and RTL (LAND_SPEED), m/s."""
    land_alt_low_m: float = setting(10.0, ge=0.0, le=100.0)
    """Above this height LAND descends at speed_down_m_s, below at land_speed_m_s (LAND_ALT_LOW), m."""
    rtl_alt_m: float = setting(15.0, ge=0.0, le=300.0)
    """RTL climbs to at least this height above home before returning (RTL_ALT), m."""
    rtl_loiter_s: float = setting(5.0, ge=0.0, le=600.0)
    """RTL hovers this long above home before descending (RTL_LOIT_TIME), s."""
    disarm_delay_s: float = setting(10.0, ge=0.0, le=127.0)
    """Armed on the ground without taking off: auto-disarm after this (DISARM_DELAY), s."""
    land_disarm_s: float = setting(1.0, ge=0.0, le=60.0)
    """After touchdown in LAND/RTL the vehicle disarms after this, s."""
    response_delay_s: float = setting(0.0, ge=0.0, le=60.0)
    """Motion commands (position/velocity targets, reposition, takeoff) take effect after this, s."""
    rates_hz: dict[str, float] = field(default_factory=dict)
    """Overrides of the default telemetry rates by message name, Hz (0 = off, at most 50)."""
    stream_unasked: bool = True
    """Stream the default telemetry from the start; False: like ArduPilot, only HEARTBEAT until asked."""
    gps_warmup_s: float = setting(5.0, ge=0.0, le=600.0)
    """Time after start until GPS fix and EKF are ready (arming is refused before), s."""
    gps_noise_m: float = setting(0.3, ge=0.0, le=10.0)
    """Standard deviation of GPS_RAW_INT / GPS log position noise, metres."""
    position_noise_m: float = setting(0.02, ge=0.0, le=10.0)
    """Standard deviation of the EKF position error in GLOBAL_POSITION_INT, metres."""
    wind_gust_m_s: float = setting(0.2, ge=0.0, le=20.0)
    """Standard deviation of the seeded wind gust velocity disturbance while flying, m/s."""
    wind_tau_s: float = setting(2.0, gt=0.0, le=600.0)
    """Correlation time of the gusts, s."""
    seed: int = setting(0, ge=-(2**62), le=2**62)
    """Seed of noise and gusts (vehicle k uses seed + k)."""
    physics_rate_hz: float = setting(50.0, ge=1.0, le=400.0)
    """Physics and controller step rate, Hz (ArduCopter's main loop runs at 400)."""
    log_rate_hz: float = setting(10.0, gt=0.0, le=100.0)
    """Rate of XKF1/POS/BAT/GPS records and ground-truth rows, Hz."""
    logs_dir: str | None = "logs"
    """Folder of DataFlash .bin and ground-truth .jsonl files (relative to the cwd); None = no logs."""
    battery_capacity_mah: float = setting(5000.0, gt=0.0, le=1e6)
    """Battery capacity (BATT_CAPACITY), mAh."""
    battery_cells: int = setting(4, ge=1, le=10)
    """Series cells of the pack (4S: 16.8 V full; BATTERY_STATUS carries at most 10)."""
    hover_current_a: float = setting(15.0, ge=0.0, le=1000.0)
    """Current drawn while hovering, A; more when accelerating and climbing."""
    battery_low_frac: float = setting(0.2, ge=0.0, le=1.0)
    """Remaining charge that triggers the low-battery failsafe (RTL), fraction of capacity."""
    battery_critical_frac: float = setting(0.1, ge=0.0, le=1.0)
    """Remaining charge that triggers the critical failsafe (LAND), fraction of capacity."""
    fs_gcs_enable: int = setting(0, ge=0, le=7)
    """GCS failsafe (FS_GCS_ENABLE, ArduCopter's values): 0 off, 1 RTL, 5 LAND, 7 BRAKE; the others RTL."""
    fs_gcs_timeout_s: float = setting(5.0, ge=2.0, le=120.0)
    """Seconds without a heartbeat from the GCS (system SYSID_MYGCS, 255) before it acts (FS_GCS_TIMEOUT)."""
    signing_key: bytes | None = None
    """MAVLink 2 signing key (32 bytes): unsigned or badly signed commands get no effect; None = no signing."""
    world: Any = None
    """World-like object with .occupied (n,e,u bool), .voxel_m, .origin_lla; None = flat ground, no obstacles."""
    faults: tuple[FaultConfig, ...] = ()
    """Per-vehicle faults, index k-1; missing ones are no faults."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise SimConfigError (a SimError and a ConfigError naming the key) on bad or inconsistent settings."""
        _checked(self, "sim")
        if (self.home_lat_deg is None) != (self.home_lon_deg is None):
            raise SimConfigError("sim", "home_lat_deg", "and home_lon_deg: give both, or neither")
        for name in ("udp_host", "tcp_host"):
            _check_host(getattr(self, name), name)
        if len(self.offsets_m) > self.vehicles:
            raise SimConfigError(
                "sim", "offsets_m", f"has {len(self.offsets_m)} offsets for {self.vehicles} vehicles"
            )
        if len(self.faults) > self.vehicles:
            raise SimConfigError(
                "sim", "faults", f"has {len(self.faults)} entries for {self.vehicles} vehicles"
            )
        if not self.battery_critical_frac <= self.battery_low_frac:
            raise SimConfigError(
                "sim",
                "battery_critical_frac",
                f"must be <= battery_low_frac ({self.battery_low_frac}), got {self.battery_critical_frac}",
            )
        for name, rate in self.rates_hz.items():
            if name not in DEFAULT_RATES_HZ:
                raise SimConfigError(
                    "sim",
                    "rates_hz",
                    f"names an unknown telemetry message {name!r} (known: {', '.join(DEFAULT_RATES_HZ)})",
                )
            if (
                isinstance(rate, bool)
                or not isinstance(rate, int | float)
                or not math.isfinite(rate)
                or not 0 <= rate <= RATE_MAX_HZ
            ):
                raise SimConfigError(
                    "sim",
                    f"rates_hz.{name}",
                    f"must be a finite number in [0, {RATE_MAX_HZ:g}] Hz, got {rate!r}",
                )
        if self.signing_key is not None and (
            not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32
        ):
            raise SimConfigError("sim", "signing_key", "must be 32 bytes (see lfscan_cli.mavlink_signing)")
        top = self.udp_port_base if self.transport == "udp" else self.tcp_port_base
        step = 1 if self.transport == "udp" else self.tcp_port_step
        if top + step * (self.vehicles - 1) > 65535:
            raise SimConfigError(
                "sim", "vehicles", f"need ports {top}..{top + step * (self.vehicles - 1)}, beyond 65535"
            )
        for k, f in enumerate(self.faults, start=1):
            if not isinstance(f, FaultConfig):
                raise SimConfigError("sim", "faults", f"entry {k} is not a FaultConfig")
            f.validate(f"sim.faults[{k - 1}]")
        if self.world is not None:
            for attr in ("occupied", "voxel_m", "origin_lla"):
                if not hasattr(self.world, attr):
                    raise SimConfigError("sim", "world", f"object has no attribute {attr!r}")

    def offset_of(self, sysid: int) -> tuple[float, float]:
        """Home offset (north_m, east_m) of vehicle `sysid` from the reference home."""
        if sysid - 1 < len(self.offsets_m):
            n, e = self.offsets_m[sysid - 1]
            return float(n), float(e)
        return 0.0, 5.0 * (sysid - 1)

    def fault_of(self, sysid: int) -> FaultConfig:
        """The configured faults of vehicle `sysid` (no faults when not given)."""
        if sysid - 1 < len(self.faults):
            return self.faults[sysid - 1]
        return FaultConfig()

    def rate_hz(self, name: str) -> float:
        """The default stream rate of telemetry message `name` (SET_MESSAGE_INTERVAL 0 restores it), Hz."""
        return float(self.rates_hz.get(name, DEFAULT_RATES_HZ[name]))

    def initial_rate_hz(self, name: str) -> float:
        """The rate `name` streams at from the start: its default, or with stream_unasked False (as
        ArduPilot) 0 for all but HEARTBEAT and the rates given in rates_hz, Hz."""
        if self.stream_unasked or name == "HEARTBEAT" or name in self.rates_hz:
            return self.rate_hz(name)
        return 0.0

    def port_of(self, sysid: int) -> int:
        """The UDP destination port or TCP listening port of vehicle `sysid`."""
        if self.transport == "udp":
            return self.udp_port_base + sysid - 1
        return self.tcp_port_base + self.tcp_port_step * (sysid - 1)


_HOSTNAME = re.compile(
    r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)


def _checked(obj: Any, where: str) -> None:
    """The project's field check (type, NaN/inf, range), its error as a SimConfigError named `where`."""
    try:
        check(obj)
    except ConfigFieldError as e:
        raise SimConfigError(where, e.key, e.problem) from None


def _check_host(host: str, name: str) -> None:
    """An IPv4/IPv6 address or a syntactically valid host name; '999.1.1.1' is neither."""
    try:
        ipaddress.ip_address(host)
        return
    except ValueError:
        pass
    # All-numeric labels would be a (bad) dotted address, not a host name.
    if not isinstance(host, str) or not _HOSTNAME.match(host) or re.fullmatch(r"[0-9.]+", host):
        raise SimConfigError("sim", name, f"must be an IP address or a host name, got {host!r}")
