"""Campaign evaluation: sortie 1 is `lfscan eval`, the map carries over, sorties_to, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lfscan_cli.rl.baselines import make_baseline
from lfscan_cli.rl.campaign import evaluate_campaign
from lfscan_cli.rl.evaluate import evaluate
from tests.rl.conftest import tiny_env_config


@pytest.mark.parametrize("name", ["greedy", "lawnmower"])
def test_first_sortie_is_the_eval_episode_and_the_map_carries_over(name: str) -> None:
    cfg = tiny_env_config()
    camp = evaluate_campaign(make_baseline(name, cfg), cfg, sorties=3, worlds=4, seed=0)
    one = evaluate(make_baseline(name, cfg), cfg, episodes=4, seed=0)
    np.testing.assert_array_equal(camp.coverage[:, 0], one.per_episode["coverage"])
    assert np.all(np.diff(camp.coverage, axis=1) >= 0)
    if name == "greedy":  # it reads the shared map, so every later sortie adds to it
        assert np.all(camp.coverage[:, 1] > camp.coverage[:, 0])
    s = camp.summary()
    assert [r["sortie"] for r in s["coverage_by_sortie"]] == [1, 2, 3]
    for key, t in (("25%", 0.25), ("50%", 0.5), ("75%", 0.75)):
        reached = camp.coverage.max(axis=1) >= t
        assert s["sorties_to"][key]["reached"] == int(reached.sum())
        first = camp.sorties_to(t)
        assert np.all(camp.coverage[reached, first[reached] - 1] >= t)


def test_two_pairs_cover_more_per_sortie_than_one() -> None:
    cfg = tiny_env_config(world=tiny_env_config().world.__class__(size_n_vox=16, size_e_vox=12, size_u_vox=6))
    one = evaluate_campaign(make_baseline("greedy", cfg), cfg, sorties=1, worlds=4, seed=1)
    two = evaluate_campaign(make_baseline("greedy", cfg), cfg, sorties=1, worlds=4, seed=1, pairs=2)
    assert two.coverage.mean() > one.coverage.mean()


def test_eval_cli_campaign_json(tmp_path) -> None:
    from lfscan_cli.cli.main import app

    cfg = tmp_path / "c.toml"
    cfg.write_text(
        "[env]\nwindow_vox = 5\nspacing_vox = 2\nmax_steps = 30\ncoarse_blocks = [2, 2, 1]\n"
        "[env.world]\nsize_n_vox = 10\nsize_e_vox = 10\nsize_u_vox = 6\nclear_top_vox = 2\n"
    )
    r = CliRunner().invoke(
        app, ["eval", "--baseline", "greedy", "-c", str(cfg), "--sorties", "2", "--episodes", "3", "--json"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert len(doc["coverage_by_sortie"]) == 2 and set(doc["sorties_to"]) == {"25%", "50%", "75%"}


def test_eval_cli_refuses_a_bad_sortie_count(capsys) -> None:
    from lfscan_cli.cli.main import main

    assert main(["eval", "--baseline", "greedy", "--sorties", "0"]) == 1
    err = capsys.readouterr().err
    assert "--sorties must be in 1..100" in err and "Traceback" not in err


def test_sorties_to_never_flatters_a_policy_with_unreached_worlds() -> None:
    from lfscan_cli.rl.campaign import CampaignResult

    cov = np.array([[0.3, 0.6, 0.7], [0.2, 0.4, 0.55], [0.1, 0.2, 0.3]])  # world 3 never reaches 50 %
    s = CampaignResult("p", 3, 3, 1, 0, cov).summary()["sorties_to"]["50%"]
    assert s["reached"] == 2 and s["mean"] is None and s["ci95"] is None
    assert s["mean_reached"] == 2.5  # over the worlds that got there only: flattering, so not `mean`
    assert s["mean_lower_bound"] == pytest.approx((2 + 3 + 4) / 3)  # unreached counted as sorties + 1
    full = CampaignResult("p", 3, 3, 1, 0, cov).summary()["sorties_to"]["25%"]
    assert full["reached"] == 3 and full["mean"] == pytest.approx(2.0) and full["ci95"][0] <= 2.0


def test_two_pair_baselines_share_the_map_and_split_the_strips() -> None:
    from lfscan_cli.env.swarm import SwarmScanEnv, strip_bounds

    cfg = tiny_env_config(world=tiny_env_config().world.__class__(size_n_vox=16, size_e_vox=12, size_u_vox=6))
    env = SwarmScanEnv(cfg, 2, 2, seed=0)
    env.reset(seed=0)
    greedy = make_baseline("greedy", cfg)
    for _ in range(5):
        env.step(greedy.act(env.obs, env.state))
    st = env.state
    # Greedy reads the world's one measured map: both pairs of a world see the same voxels measured.
    np.testing.assert_array_equal(st.measured[0], st.measured[1])
    assert st.measured[0].any()
    camp_mower = make_baseline("lawnmower", cfg)
    evaluate_campaign(camp_mower, cfg, sorties=1, worlds=2, pairs=2)
    bounds = camp_mower.n_bounds.reshape(2, 2, 2)
    assert [tuple(b) for b in bounds[0]] == [strip_bounds(16, 2, p, cfg.separation_vox) for p in range(2)]


def test_resuming_lawnmower_gets_past_obstacles_on_its_way_back() -> None:
    # Held-out world 0 of the shipped config: on the way back to where sortie 2 left off, the way
    # east is blocked one voxel above the target. The transit used to descend there, climb again,
    # descend ... until the battery sent it home, in sortie 3 and every sortie after (0 % each).
    from lfscan_cli.rl.run import load_train_config
    from tests.conftest import REPO_ROOT

    cfg = load_train_config(REPO_ROOT / "policies" / "default" / "train.toml").env
    camp = evaluate_campaign(make_baseline("lawnmower", cfg), cfg, sorties=4, worlds=1, seed=0)
    gains = np.diff(np.r_[0.0, camp.coverage[0]])
    assert np.all(gains[2:] > 0.01), gains


def test_eval_campaign_refuses_a_gas_observing_policy(capsys) -> None:
    """Coverage campaigns carry no plume: policies/plume3 would fly on all-zero gas inputs (one line, exit 1)."""
    from lfscan_cli.cli.main import main

    assert main(["eval", "policies/plume3", "--sorties", "2", "--episodes", "2"]) == 1
    err = capsys.readouterr().err.strip()
    assert "observes gas" in err and "gas_targets.py" in err and len(err.splitlines()) == 1
    assert "Traceback" not in err
