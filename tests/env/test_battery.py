"""The pure battery rules (env/battery.py) against the rules written out by hand from the config."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import EnvConfig
from lfscan_cli.env import actions as A
from lfscan_cli.env.battery import rtl_cost_frac, step_drain_frac
from lfscan_cli.world.geometry import orbit_arc_length_vox


def _by_hand(cfg: EnvConfig, action: int, moved: bool, bearing: int, home: tuple[float, float]):
    if action == A.RETURN:
        return home
    lh, fh = cfg.leader_hover_frac_per_step, cfg.follower_hover_frac_per_step
    if not moved:
        return lh, fh
    if action in (A.ORBIT_CW, A.ORBIT_CCW):
        step = 1 if action == A.ORBIT_CW else -1
        return lh, fh + orbit_arc_length_vox(
            bearing, step, cfg.spacing_vox
        ) * cfg.follower_horizontal_frac_per_vox
    kind = {A.UP: "climb", A.DOWN: "descend"}.get(action, "horizontal")
    return (
        lh + getattr(cfg, f"leader_{kind}_frac_per_vox"),
        fh + getattr(cfg, f"follower_{kind}_frac_per_vox"),
    )


def test_every_action_bearing_and_outcome_matches_the_rule_by_hand() -> None:
    cfg = EnvConfig(spacing_vox=3, follower_horizontal_frac_per_vox=0.003, leader_climb_frac_per_vox=0.007)
    rows = [(a, m, b) for a in range(9) for m in (False, True) for b in range(8)]
    action = np.array([r[0] for r in rows])
    moved = np.array([r[1] for r in rows])
    bearing = np.array([r[2] for r in rows])
    home = np.tile([0.03, 0.04], (len(rows), 1))
    got = step_drain_frac(cfg, action, moved, bearing, home)
    assert got.shape == (len(rows), 2) and got.dtype == np.float64
    for i, (a, m, b) in enumerate(rows):
        assert got[i].tolist() == pytest.approx(_by_hand(cfg, a, m, b, (0.03, 0.04)), abs=1e-15), (a, m, b)


def test_trip_home_prices_horizontal_climb_and_descent() -> None:
    cfg = EnvConfig()
    cost = rtl_cost_frac(np.array([[3, 4, 5], [0, 0, 2]]), np.array([[0, 0, 2], [0, 0, 5]]), cfg)
    # 5 voxels horizontally and 3 down; 3 up.
    assert cost[0].tolist() == pytest.approx(
        [
            5 * 0.002 + 3 * 0.001,
            5 * cfg.follower_horizontal_frac_per_vox + 3 * cfg.follower_descend_frac_per_vox,
        ]
    )
    assert cost[1].tolist() == pytest.approx([3 * 0.004, 3 * 0.005])
