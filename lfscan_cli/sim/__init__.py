"""The embedded MAVLink copter simulator (ArduCopter-like).

    with Simulator(SimConfig(vehicles=2)) as sim:      # start(): binds, opens logs, starts the thread
        urls = sim.connection_urls()                   # ["udpin://0.0.0.0:14540", "udpin://0.0.0.0:14541"]
        truth = sim.vehicle(1)                         # VehicleTruth: NED/LLA, velocity, mode, armed, ...
        sim.wait_vehicle(1, lambda v: v.armed, 10.0)   # SimError on timeout
        sim.set_fault(2, packet_loss_pct=20)           # any FaultConfig field, at run time
        sim.start_outage(2, 5.0); sim.fail_battery(1, 0.2); sim.lose_gps(1, 3.0)
        sim.log_paths(1); sim.link_stats(1); sim.home_lla(1); sim.flush_logs()
                                                       # stop() on exit: thread joined, logs closed

Truth positions (`north_m`, `east_m`, `down_m`) are NED metres from the reference home (SimConfig
home_lat/lon/alt, or the world's centre column); `home_*_m` give each vehicle's home in that frame.
"""

from lfscan_cli.ardupilot import COPTER_MODE_NAMES as MODE_NAMES
from lfscan_cli.ardupilot import unix_to_gps as gps_week_ms  # GPS time is an ArduPilot fact
from lfscan_cli.sim.config import DEFAULT_RATES_HZ, FaultConfig, SimConfig
from lfscan_cli.sim.link import LinkStats
from lfscan_cli.sim.simulator import Simulator
from lfscan_cli.sim.vehicle import VehicleTruth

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
