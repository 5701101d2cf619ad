"""Configuration of the embedded copter simulator: vehicles, links, physics, faults, logs."""

from __future__ import annotations

import ipaddress
import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, Literal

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


@dataclass
class FaultConfig:
    """Faults of one vehicle and its link; times count from the simulator start."""

    packet_loss_pct: float = 0.0
    """Share of packets dropped in each direction, percent (0..100)."""
    extra_latency_s: float = 0.0
    """Delay added to every packet in each direction, seconds (one-way)."""
    jitter_s: float = 0.0
    """Extra random delay per packet, uniform in [0, jitter_s], seconds (may reorder packets)."""
    outage_start_s: float | None = None
    """Start of a full link outage (no packet either way), seconds after start; None = none."""
    outage_duration_s: float = 0.0
    """Length of that outage, seconds."""
    battery_failure_at_s: float | None = None
    """When the battery loses capacity, seconds after start; None = never."""
    capacity_after_frac: float = 0.3
    """Battery charge left after the failure, as a fraction of the nominal capacity (0..1)."""
    gps_loss_at_s: float | None = None
    """When GPS fix is lost, seconds after start; None = never."""
    gps_loss_duration_s: float | None = None
    """How long GPS stays lost, seconds; None = for the rest of the run."""

    def validate(self, where: str = "fault") -> None:
        """Raise SimError on out-of-range values."""
        _check_finite(self, where + ": ")
        if not 0.0 <= self.packet_loss_pct <= 100.0:
            raise SimError(f"{where}: packet_loss_pct must be in 0..100, got {self.packet_loss_pct}")
        for name in (
            "extra_latency_s",
            "jitter_s",
            "outage_start_s",
            "outage_duration_s",
            "battery_failure_at_s",
            "gps_loss_at_s",
            "gps_loss_duration_s",
        ):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise SimError(f"{where}: {name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.capacity_after_frac <= 1.0:
            raise SimError(f"{where}: capacity_after_frac must be in 0..1, got {self.capacity_after_frac}")


@dataclass
class SimConfig:
    """Everything the simulator needs; defaults behave like ArduCopter SITL with two copters."""

    vehicles: int = 2
    """Number of copters; vehicle k has MAVLink system id k."""
    home_lat_deg: float | None = None
    """Latitude of the reference home (vehicle offsets are from it), degrees; None = world centre or CMAC."""
    home_lon_deg: float | None = None
    """Longitude of the reference home, degrees."""
    home_alt_m: float | None = None
    """Ground altitude AMSL at home, metres; with a world the ground comes from the terrain."""
    offsets_m: tuple[tuple[float, float], ...] = ()
    """Per-vehicle home offset (north_m, east_m) from the reference home; missing ones: 5 m east steps."""
    transport: Literal["udp", "tcp"] = "udp"
    """udp: vehicle k sends to udp_host:udp_port_base+k-1; tcp: vehicle k listens on tcp_port_base+step*(k-1)."""
    udp_host: str = "127.0.0.1"
    """Where the UDP vehicles send (the client listens there with udpin://)."""
    udp_port_base: int = 14540
    """UDP port of vehicle 1; vehicle k uses base + k - 1."""
    tcp_host: str = "127.0.0.1"
    """Address the TCP servers bind to."""
    tcp_port_base: int = 5760
    """TCP port of vehicle 1."""
    tcp_port_step: int = 10
    """TCP port step between vehicles (ArduPilot SITL instances: 10)."""
    speed_m_s: float = 5.0
    """Horizontal speed limit in GUIDED/RTL (WPNAV_SPEED), m/s."""
    speed_up_m_s: float = 2.5
    """Climb speed limit (WPNAV_SPEED_UP), m/s."""
    speed_down_m_s: float = 1.5
    """Descent speed limit (WPNAV_SPEED_DN), m/s."""
    accel_m_s2: float = 2.5
    """Horizontal acceleration limit (WPNAV_ACCEL), m/s^2."""
    accel_z_m_s2: float = 1.0
    """Vertical acceleration limit (WPNAV_ACCEL_Z), m/s^2."""
    pos_gain_xy: float = 1.0
    """Horizontal position controller P gain (PSC_POSXY_P), 1/s; higher converges faster."""
    pos_gain_z: float = 1.0
    """Vertical position controller P gain (PSC_POSZ_P), 1/s."""
    land_speed_m_s: float = 0.5
    """Final descent speed in LAND and RTL (LAND_SPEED), m/s."""
    land_alt_low_m: float = 10.0
    """Above this height LAND descends at speed_down_m_s, below at land_speed_m_s (LAND_ALT_LOW), m."""
    rtl_alt_m: float = 15.0
    """RTL climbs to at least this height above home before returning (RTL_ALT), m."""
    rtl_loiter_s: float = 5.0
    """RTL hovers this long above home before descending (RTL_LOIT_TIME), s."""
    disarm_delay_s: float = 10.0
    """Armed on the ground without taking off: auto-disarm after this (DISARM_DELAY), s."""
    land_disarm_s: float = 1.0
    """After touchdown in LAND/RTL the vehicle disarms after this, s."""
    response_delay_s: float = 0.0
    """Motion commands (position/velocity targets, reposition, takeoff) take effect after this, s."""
    rates_hz: dict[str, float] = field(default_factory=dict)
    """Overrides of the default telemetry rates by message name, Hz (0 = off)."""
    gps_warmup_s: float = 5.0
    """Time after start until GPS fix and EKF are ready (arming is refused before), s."""
    gps_noise_m: float = 0.3
    """Standard deviation of GPS_RAW_INT / GPS log position noise, metres."""
    position_noise_m: float = 0.02
    """Standard deviation of the EKF position error in GLOBAL_POSITION_INT, metres."""
    wind_gust_m_s: float = 0.2
    """Standard deviation of the seeded wind gust velocity disturbance while flying, m/s."""
    wind_tau_s: float = 2.0
    """Correlation time of the gusts, s."""
    seed: int = 0
    """Seed of noise and gusts (vehicle k uses seed + k)."""
    physics_rate_hz: float = 50.0
    """Physics and controller step rate, Hz."""
    log_rate_hz: float = 10.0
    """Rate of XKF1/POS/BAT/GPS records and ground-truth rows, Hz."""
    logs_dir: str | None = "logs"
    """Folder of DataFlash .bin and ground-truth .jsonl files (relative to the cwd); None = no logs."""
    battery_capacity_mah: float = 5000.0
    """Battery capacity (BATT_CAPACITY), mAh."""
    battery_cells: int = 4
    """Series cells of the pack (4S: 16.8 V full)."""
    hover_current_a: float = 15.0
    """Current drawn while hovering, A; more when accelerating and climbing."""
    battery_low_frac: float = 0.2
    """Remaining charge that triggers the low-battery failsafe (RTL), fraction of capacity."""
    battery_critical_frac: float = 0.1
    """Remaining charge that triggers the critical failsafe (LAND), fraction of capacity."""
    fs_gcs_enable: int = 0
    """GCS failsafe (FS_GCS_ENABLE, ArduCopter's values): 0 off, 1 RTL, 5 LAND, 7 BRAKE; others RTL."""
    fs_gcs_timeout_s: float = 5.0
    """Seconds without a heartbeat from the GCS (system SYSID_MYGCS, 255) before it acts (FS_GCS_TIMEOUT)."""
    signing_key: bytes | None = None
    """MAVLink 2 signing key (32 bytes): unsigned or badly signed commands get no effect; None = no signing."""
    world: Any = None
    """World-like object with .occupied (n,e,u bool), .voxel_m, .origin_lla; None = flat ground, no obstacles."""
    faults: tuple[FaultConfig, ...] = ()
    """Per-vehicle faults, index k-1; missing ones are no faults."""

    def validate(self) -> None:
        """Raise SimError on inconsistent settings."""
        if not 1 <= self.vehicles <= 250:
            raise SimError(f"vehicles must be in 1..250, got {self.vehicles}")
        _check_finite(self, "")
        if self.home_lat_deg is not None and not -90.0 <= self.home_lat_deg <= 90.0:
            raise SimError(f"home latitude must be in -90..90 degrees, got {self.home_lat_deg}")
        if self.home_lon_deg is not None and not -180.0 <= self.home_lon_deg <= 180.0:
            raise SimError(f"home longitude must be in -180..180 degrees, got {self.home_lon_deg}")
        if (self.home_lat_deg is None) != (self.home_lon_deg is None):
            raise SimError("give both home latitude and longitude, or neither")
        if self.home_alt_m is not None and not -500.0 <= self.home_alt_m <= 10000.0:
            raise SimError(f"home altitude must be in -500..10000 m AMSL, got {self.home_alt_m}")
        for k, off in enumerate(self.offsets_m, start=1):
            if len(off) != 2 or not all(math.isfinite(float(x)) for x in off):
                raise SimError(
                    f"offset of vehicle {k} must be two finite numbers (north_m, east_m), got {off}"
                )
        for name in ("udp_host", "tcp_host"):
            _check_host(getattr(self, name), name)
        if not 1 <= self.tcp_port_step <= 1000:
            raise SimError(f"tcp_port_step must be in 1..1000, got {self.tcp_port_step}")
        if self.battery_cells < 1:
            raise SimError(f"battery_cells must be >= 1, got {self.battery_cells}")
        if self.transport not in ("udp", "tcp"):
            raise SimError(f"transport must be udp or tcp, got {self.transport!r}")
        if len(self.offsets_m) > self.vehicles:
            raise SimError(f"{len(self.offsets_m)} offsets given for {self.vehicles} vehicles")
        if len(self.faults) > self.vehicles:
            raise SimError(f"{len(self.faults)} fault settings given for {self.vehicles} vehicles")
        for name in (
            "speed_m_s",
            "speed_up_m_s",
            "speed_down_m_s",
            "accel_m_s2",
            "accel_z_m_s2",
            "land_speed_m_s",
            "pos_gain_xy",
            "pos_gain_z",
            "physics_rate_hz",
            "log_rate_hz",
            "battery_capacity_mah",
        ):
            if not getattr(self, name) > 0:
                raise SimError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "response_delay_s",
            "gps_warmup_s",
            "gps_noise_m",
            "position_noise_m",
            "wind_gust_m_s",
            "land_alt_low_m",
            "rtl_alt_m",
            "rtl_loiter_s",
            "disarm_delay_s",
            "land_disarm_s",
            "hover_current_a",
        ):
            if getattr(self, name) < 0:
                raise SimError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.wind_tau_s > 0:
            raise SimError(f"wind_tau_s must be > 0, got {self.wind_tau_s}")
        if not 0.0 <= self.battery_critical_frac <= self.battery_low_frac <= 1.0:
            raise SimError(
                "battery fractions must satisfy 0 <= battery_critical_frac <= battery_low_frac <= 1, "
                f"got {self.battery_critical_frac} and {self.battery_low_frac}"
            )
        for name, rate in self.rates_hz.items():
            if name not in DEFAULT_RATES_HZ:
                raise SimError(
                    f"unknown telemetry message {name!r} in rates_hz (known: {', '.join(DEFAULT_RATES_HZ)})"
                )
            if not (isinstance(rate, int | float) and math.isfinite(rate) and rate >= 0):
                raise SimError(f"rate of {name} must be a finite number >= 0, got {rate}")
        top = self.udp_port_base if self.transport == "udp" else self.tcp_port_base
        step = 1 if self.transport == "udp" else self.tcp_port_step
        if not (1 <= top and top + step * (self.vehicles - 1) <= 65535):
            raise SimError(f"ports {top}..{top + step * (self.vehicles - 1)} are out of range")
        for k, f in enumerate(self.faults, start=1):
            f.validate(f"fault of vehicle {k}")
        if self.world is not None:
            for attr in ("occupied", "voxel_m", "origin_lla"):
                if not hasattr(self.world, attr):
                    raise SimError(f"world object has no attribute {attr!r}")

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
        """The initial stream rate of telemetry message `name`, Hz."""
        return float(self.rates_hz.get(name, DEFAULT_RATES_HZ[name]))

    def port_of(self, sysid: int) -> int:
        """The UDP destination port or TCP listening port of vehicle `sysid`."""
        if self.transport == "udp":
            return self.udp_port_base + sysid - 1
        return self.tcp_port_base + self.tcp_port_step * (sysid - 1)


_HOSTNAME = re.compile(
    r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$"
)


def _check_finite(obj: Any, prefix: str) -> None:
    """Raise SimError when a float field is NaN or infinite (comparisons with NaN pass silently)."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise SimError(f"{prefix}{f.name} must be a finite number, got {v}")


def _check_host(host: str, name: str) -> None:
    """An IPv4/IPv6 address or a syntactically valid host name; '999.1.1.1' is neither."""
    try:
        ipaddress.ip_address(host)
        return
    except ValueError:
        pass
    # All-numeric labels would be a (bad) dotted address, not a host name.
    if not isinstance(host, str) or not _HOSTNAME.match(host) or re.fullmatch(r"[0-9.]+", host):
        raise SimError(f"{name}: {host!r} is not a valid IP address or host name")
