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
