"""MAVSDK 4 (the native binding) flies both vehicles of one simulator: the acceptance test."""

from __future__ import annotations

import math
import time

import pymap3d
import pytest

from lfscan_cli.sim import Simulator
from tests.sim.conftest import fast_config

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

pytestmark = pytest.mark.slow


def _until(fn, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while True:
        v = fn()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_mavsdk_flies_two_vehicles_takeoff_goto_rtl() -> None:
    cfg = fast_config(vehicles=2, offsets_m=((0.0, 0.0), (0.0, 8.0)))
    with Simulator(cfg) as sim:
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            for url in sim.connection_urls():
                assert url.startswith("udpin://0.0.0.0:")
                assert m.add_any_connection(url) == mavsdk.ConnectionResult.SUCCESS
            systems = _until(
                lambda: (
                    (s := {x.get_system_id(): x for x in m.get_systems() if x.has_autopilot()})
                    and len(s) == 2
                    and s
                ),
                10,
                "two autopilots",
            )
            assert sorted(systems) == [1, 2]
            act = {k: Action(s) for k, s in systems.items()}
            tel = {k: Telemetry(s) for k, s in systems.items()}
            for k in systems:
                _until(lambda k=k: systems[k].autopilot_type() == mavsdk.Autopilot.ARDUPILOT, 3, "ArduPilot")

                def ready(k=k):
                    h = tel[k].health()
                    return (
                        h.is_armable
                        and h.is_global_position_ok
                        and h.is_home_position_ok
                        and h.is_local_position_ok
                    )

                _until(ready, 10, f"vehicle {k} health")
            # Parameters through MAVSDK's param client (ArduPilot encodings).
            assert Param(systems[2]).get_param_int("SYSID_THISMAV") == 2
            assert Param(systems[1]).get_param_float("WPNAV_SPEED") == pytest.approx(1200.0)
            homes = {k: tel[k].home() for k in systems}
            assert homes[2].longitude_deg > homes[1].longitude_deg  # vehicle 2 is 8 m east
            for k in systems:
                act[k].set_takeoff_altitude(8.0)
                act[k].arm()
                act[k].takeoff()
            for k in systems:
                _until(
                    lambda k=k: tel[k].in_air() and tel[k].position().relative_altitude_m > 7.0,
                    15,
                    f"{k} takeoff",
                )
            targets = {}
            for k in systems:
                h = sim.home_lla(k)
                lat, lon, alt = pymap3d.ned2geodetic(20.0, -10.0, -10.0, *h)
                targets[k] = (lat, lon, alt)
                act[k].goto_location(lat, lon, alt, 90.0)
            for k in systems:
                lat, lon, alt = targets[k]

                def arrived(k=k, lat=lat, lon=lon, alt=alt):
                    p = tel[k].position()
                    n, e, d = pymap3d.geodetic2ned(
                        p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, lat, lon, alt
                    )
                    return math.hypot(n, e) < 1.0 and abs(d) < 1.0

                _until(arrived, 20, f"{k} at the goto target")
                truth = sim.vehicle(k)
                assert truth.mode_name == "GUIDED"
                assert (
                    math.hypot(
                        truth.north_m - truth.home_north_m - 20.0, truth.east_m - truth.home_east_m + 10.0
                    )
                    < 1.2
                )
            for k in systems:
                act[k].return_to_launch()
            for k in systems:
                _until(lambda k=k: not tel[k].armed(), 40, f"{k} disarmed after RTL")
                truth = sim.vehicle(k)
                assert truth.landed and truth.mode_name == "RTL"
                assert math.hypot(truth.north_m - truth.home_north_m, truth.east_m - truth.home_east_m) < 0.5
                _until(lambda k=k: not tel[k].in_air(), 2, f"{k} on the ground")
        finally:
            m.destroy()
