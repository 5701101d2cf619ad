"""The embedded MAVLink copter simulator (ArduCopter-like): `Simulator(SimConfig(...))`."""

from lfscan_cli.sim.config import DEFAULT_RATES_HZ, FaultConfig, SimConfig
from lfscan_cli.sim.link import LinkStats
from lfscan_cli.sim.simulator import Simulator, gps_week_ms
from lfscan_cli.sim.vehicle import MODE_NAMES, VehicleTruth

__all__ = [
    "DEFAULT_RATES_HZ",
    "MODE_NAMES",
    "FaultConfig",
    "LinkStats",
    "SimConfig",
    "Simulator",
    "VehicleTruth",
    "gps_week_ms",
]
