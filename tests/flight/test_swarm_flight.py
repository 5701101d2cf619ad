"""Several pairs in one flight: the swarm shield's separation, launches per strip, a 2-pair flight."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lfscan_cli.errors import SafetyError
from lfscan_cli.flight.safety import SafetyConfig, Shield
from lfscan_cli.flight.swarm import Separation, SwarmShield, choose_pair_launches, pair_sysids
from tests.flight.conftest import FAST_SIM, free_udp_pair


def _world():
    from lfscan_cli.world import WorldConfig, generate_world

    wc = WorldConfig(
        size_n_vox=16, size_e_vox=12, size_u_vox=11, voxel_m=3.0, hill_height_vox=2.0, tree_density=0.02,
        building_density=0.0, clear_top_vox=6,
    )  # fmt: skip
    return wc, generate_world(wc, 0)


def test_swarm_shield_keeps_targets_apart_from_other_pairs() -> None:
    _, world = _world()
    sep = Separation(world, separation_m=6.0)
    shield = SwarmShield(Shield(world, SafetyConfig()), sep, pair_sysids(1))
    sep.note(3, np.array([20.0, 18.0, -19.5]))  # pair 2's leader was sent here
    sep.note(2, np.array([10.0, 18.0, -19.5]))  # our own follower: not a separation concern
    with pytest.raises(SafetyError, match="from system 3's target"):
        shield.check(1, (20.0, 22.0, -19.5), None)
    assert shield.refused == 1
    ct = shield.check(1, (10.5, 18.0, -19.5), None)  # 9.5 m from pair 2, next to our own follower
    assert ct.sysid == 1 and sep.targets[1][0] == pytest.approx(10.5)
    # The policy's action mask drops the moves whose end voxels come too close.
    v = world.voxel_m
    lead = np.array([5, 5, 6])
    sep.note(4, np.array([(lead[0] + 1.5) * v, (lead[1] + 0.5) * v, -(lead[2] + 0.5) * v]))
    mask = shield.action_mask(lead, lead + np.array([0, 2, 0]), 2, 2)
    from lfscan_cli.env.actions import NORTH, RETURN

    assert not mask[NORTH] and mask[RETURN]


def test_pair_launches_are_in_their_strips() -> None:
    _, world = _world()
    launches = choose_pair_launches(world, 2, 2, 2, 0, SafetyConfig(), 1)
    assert launches[0].leader_vox[0] < 8 <= launches[1].leader_vox[0]
    assert launches[0].follower_vox[0] < 8 <= launches[1].follower_vox[0]


@pytest.mark.slow
def test_two_pairs_fly_on_the_embedded_simulator(tmp_path) -> None:
    """A 2-pair flight (4 vehicles): all land at staggered altitudes, the tlog keeps them apart (~60 s)."""
    from lfscan_cli.env.config import EnvConfig
    from lfscan_cli.flight.config import FlightConfig
    from lfscan_cli.flight.fly import FlightInputs
    from lfscan_cli.flight.swarm import fly_swarm_sitl
    from lfscan_cli.rl.policy import make_baseline

    wc, world = _world()
    ec = EnvConfig(world=wc, window_vox=5, spacing_vox=2, coarse_blocks=(2, 2, 2), separation_vox=2)
    inputs = FlightInputs(world, ec, make_baseline("greedy", ec, 0), {"policy": "baseline:greedy"})
    cfg = FlightConfig(max_steps=6, step_timeout_s=20.0, land_timeout_s=90.0)
    port = free_udp_pair()
    summary = fly_swarm_sitl(
        inputs, tmp_path / "run", 2, config=cfg, sim_overrides={**FAST_SIM, "udp_port_base": port + 2}
    )
    assert summary["exit_code"] == 0, summary["message"]
    assert summary["landed"] and summary["vehicles"] == 4 and summary["coverage"] > 0
    assert summary["separation"]["vehicles_seen"] == [1, 2, 3, 4]
    assert summary["separation"]["min_m"] >= summary["separation_m"]
    alts = []
    for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines():
        ev = json.loads(line)
        if ev.get("event") == "rtl_alt" or ev.get("kind") == "rtl_alt" or "rtl_alt_m" in ev:
            alts.append((ev["sysid"], ev["rtl_alt_m"]))
    assert sorted(s for s, _ in alts) == [1, 2, 3, 4]
    assert len({round(a, 1) for _, a in alts}) == 4


def test_continue_reads_an_earlier_runs_map_and_refuses_another_world(tmp_path) -> None:
    from lfscan_cli.errors import FlightError
    from lfscan_cli.flight.report import load_campaign_map, write_coverage
    from lfscan_cli.world import generate_world

    wc, world = _world()
    measured = np.zeros(world.shape, dtype=bool)
    measured[2:5, 3, 6] = True
    write_coverage(tmp_path, world, measured, np.array([1, 1, 6]), [], {})
    got, record = load_campaign_map(tmp_path, world)
    np.testing.assert_array_equal(got, measured & ~world.occupied)
    assert record["run_dir"] == str(tmp_path) and record["coverage"] > 0
    with pytest.raises(FlightError, match="another world"):
        load_campaign_map(tmp_path, generate_world(wc, 1))
    with pytest.raises(FlightError, match="no coverage.npz"):
        load_campaign_map(tmp_path / "nope", world)
