"""The shipped policy loads, is small, and `lfscan eval policies/default` reproduces its model card."""

from __future__ import annotations

import json

import pytest

from tests.conftest import REPO_ROOT

SHIPPED = REPO_ROOT / "policies" / "default"


def test_shipped_policy_files_are_small_and_load() -> None:
    from lfscan_cli.rl.policy import load_policy

    assert (SHIPPED / "policy.safetensors").stat().st_size < 5_000_000
    pol = load_policy(SHIPPED)
    assert pol.deterministic and pol.env_config.window_vox == 11


@pytest.mark.slow
def test_eval_reproduces_the_model_card(run_cli) -> None:
    card = json.loads((SHIPPED / "eval.json").read_text())
    r = run_cli("eval", SHIPPED, "--episodes", str(card["episodes"]), "--seed", str(card["seed"]), "--json")
    assert r.code == 0, r.err
    got = r.json()
    want = card["policies"]["learned"]
    for key in ("coverage", "reward", "steps"):
        lo, hi = want[f"{key}_ci95"]
        assert lo <= got[f"{key}_mean"] <= hi, (key, got[f"{key}_mean"], want[f"{key}_ci95"])
    # The card's claim: above every baseline, with non-overlapping intervals for random and lawnmower.
    for name in ("random", "lawnmower", "greedy"):
        r = run_cli(
            "eval",
            "--baseline",
            name,
            "--config",
            SHIPPED / "train.toml",
            "--episodes",
            str(card["episodes"]),
            "--json",
        )
        assert r.code == 0, r.err
        base = r.json()
        assert base["coverage_mean"] == pytest.approx(card["policies"][name]["coverage_mean"], rel=1e-9)
        assert got["coverage_mean"] > base["coverage_mean"], name
        if name != "greedy":
            assert got["coverage_ci95"][0] > base["coverage_ci95"][1], name
