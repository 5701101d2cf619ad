"""Real ArduPilot SITL: the launcher's command line always; a flight when an arducopter binary exists."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.flight.mission import LaunchPlan
from lfscan_cli.flight.sitl import ArduCopterPair, sitl_command
from lfscan_cli.world import World


def test_sitl_command_and_homes(tmp_path) -> None:
    cmd = sitl_command("/opt/arducopter", 1, "47.1,8.2,500.00,0", tmp_path / "p.parm")
    assert cmd[:3] == ["/opt/arducopter", "--model", "x"]  # X-frame physics for FRAME_TYPE 1
    assert cmd[cmd.index("-I") + 1] == "1" and cmd[cmd.index("--sysid") + 1] == "2"
    assert cmd[cmd.index("--home") + 1] == "47.1,8.2,500.00,0"
    occ = np.zeros((8, 8, 6), dtype=bool)
    occ[:, :, :2] = True
    occ[4, 4, 2] = True  # under the follower: bearing 1 (north-east), spacing 2 -> offset (1, 1)
    world = World(occupied=occ, voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    fake = tmp_path / "arducopter"
    fake.write_text("")
    pair = ArduCopterPair(
        str(fake), world, LaunchPlan(np.array([3, 3, 3]), 1, np.array([4, 4, 3])), 2, tmp_path
    )
    homes = [h.split(",") for h in pair.homes()]
    assert float(homes[0][2]) == pytest.approx(404.0, abs=0.01)  # two ground layers of 2 m
    assert float(homes[1][2]) == pytest.approx(406.0, abs=0.01)  # follower launches on the extra block
    assert pair.connection_urls() == ["tcpout://127.0.0.1:5760", "tcpout://127.0.0.1:5770"]


# The flights on the real binary are tests/flight/test_ardupilot.py (both modes, a baseline, orbit, rtl, SIGKILL).


def test_sitl_safety_keeps_targets_above_the_sitls_flat_ground(tmp_path) -> None:
    """ArduPilot SITL's ground is flat at the home altitude: a voxel free in the world but below that
    plane (lower terrain elsewhere) is refused; the lowest voxel above it stays flyable."""
    from lfscan_cli.flight.safety import SafetyConfig, Shield
    from lfscan_cli.flight.sitl import floor_vox, sitl_safety

    occ = np.zeros((8, 8, 6), dtype=bool)
    occ[:, :, :1] = True
    occ[2:6, 2:6, 1] = True  # the homes stand on a 2 m rise; the terrain around it is a layer lower
    world = World(occupied=occ, voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    fake = tmp_path / "arducopter"
    fake.write_text("")
    pair = ArduCopterPair(
        str(fake), world, LaunchPlan(np.array([3, 3, 3]), 1, np.array([4, 4, 3])), 2, tmp_path
    )
    assert pair.ground_up_m() == [4.0, 4.0]
    plain = Shield(world, SafetyConfig())
    sitl = Shield(world, sitl_safety(None, pair.ground_up_m(), world.voxel_m))
    below = (1 * 2.0 + 1.0, 1 * 2.0 + 1.0, -(1 * 2.0 + 1.0))  # voxel (1, 1, 1): free, 1 m above its terrain
    assert plain.violation(below, None) is None  # the world alone would send it
    assert "outside the mission volume" in (sitl.violation(below, None) or "")
    assert sitl.is_flyable(np.array([1, 1, 2])) and not sitl.is_flyable(np.array([1, 1, 1]))
    assert (
        sitl_safety(SafetyConfig(min_up_m=9.0), [4.0, 6.0], 2.0).min_up_m == 9.0
    )  # a higher own bound stays
    assert sitl_safety(SafetyConfig(), [4.0, 6.0], 2.0).min_up_m == pytest.approx(6.5)  # the higher home
    # The policy's state: voxels below the lowest flyable layer are ground (the SITL's plane).
    assert floor_vox(sitl_safety(None, pair.ground_up_m(), 2.0).min_up_m, 2.0) == 2
    assert floor_vox(17.0, 4.0) == 4 and floor_vox(4.0, 4.0) == 1
