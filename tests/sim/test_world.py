"""Terrain and obstacles: home on the ground of a world, collisions stop the vehicle and are reported."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.sim import Simulator
from lfscan_cli.world.grid import World
from tests.sim.conftest import fast_config

pytestmark = pytest.mark.slow

ORIGIN = (47.3977, 8.5456, 488.0)


def _world() -> World:
    occ = np.zeros((20, 20, 10), dtype=bool)
    occ[:, :, 0] = True  # 2 m of ground everywhere
    occ[9:12, 9:12, 1] = True  # a 4 m plateau under the default home (the centre column)
    occ[:, 14, :] = True  # a wall from 28 to 30 m east, 20 m high
    return World(occupied=occ, voxel_m=2.0, origin_lla=ORIGIN)


def test_home_on_terrain_and_collision_with_a_wall(client_factory) -> None:
    cfg = fast_config(world=_world(), speed_m_s=5.0)
    with Simulator(cfg) as sim:
        home = sim.home_lla(1)
        n, e, d = pymap3d.geodetic2ned(*home, *ORIGIN)
        assert (n, e, -d) == pytest.approx((20.0, 20.0, 4.0), abs=0.01)
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 6) == mav.MAV_RESULT_ACCEPTED
        sim.wait_vehicle(1, lambda v: v.height_m > 5.5, 10)
        # A target beyond the wall: the vehicle hits it, stops in front of it and says so.
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000, 0, 16, -6, 0, 0, 0, 0, 0, 0, 0, 0
        )
        v = sim.wait_vehicle(1, lambda v: v.collisions > 0, 10)
        c.recv("STATUSTEXT", 3, lambda m: "collision" in m.text.lower())
        assert 7.0 < v.east_m - v.home_east_m < 8.0  # the wall starts 8 m east of home
        v = sim.wait_vehicle(1, lambda v: abs(v.vn_m_s) + abs(v.ve_m_s) < 0.05, 3)
        assert v.east_m - v.home_east_m < 8.0 and v.collisions >= 1
        # Land beside the plateau: on the 2 m ground, 2 m below home.
        assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        v = sim.wait_vehicle(1, lambda v: v.landed, 15)
        assert v.height_m == pytest.approx(-2.0, abs=0.01)
