"""The campaign-trained plume policy (policies/plume3): loads, acts, and its train.toml is its config."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from lfscan_cli.env import BatchedScanEnv

POLICIES = Path(__file__).resolve().parents[2] / "policies"


def test_plume3_loads_and_acts_on_its_env():
    from lfscan_cli.rl.policy import load_policy

    pol = load_policy(POLICIES / "plume3")
    cfg = pol.env_config
    g = cfg.gas
    assert g is not None and g.observe and g.observe_frame and g.episode.randomize
    assert cfg.r_gas_cell > 0 and cfg.campaign_sorties == 1  # flies one sortie at a time
    assert pol.meta["trained"]["campaign_sorties"] == 3
    env = BatchedScanEnv(dataclasses.replace(cfg, world_pool_size=2), num_envs=3, seed=0)
    obs = env.reset()
    assert obs["vec"].shape == (3, 77)
    for _ in range(5):
        a = pol.act(obs, env.state)
        assert a.shape == (3,) and (a >= 0).all() and (a < 9).all()
        obs, *_ = env.step(a)


def test_plume3_train_toml_is_the_config_it_was_trained_with():
    """train.toml (the README's command) builds the env config in policy.json (but the campaign length,
    which the policy folder sets to 1), and starts from the shipped policies/plume2 (a fresh clone has it)."""
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.rl.run import load_train_config

    path = POLICIES / "plume3" / "train.toml"
    doc = tomllib.loads(path.read_text())
    assert doc["train"]["init_policy"] == "policies/plume2"
    assert (POLICIES.parent / doc["train"]["init_policy"] / "policy.safetensors").is_file()
    cfg = load_train_config(path)  # `lfscan train --config` without --preset: the file's own base
    assert cfg.env.campaign_sorties == 3
    env = dataclasses.replace(cfg.env, campaign_sorties=1)
    assert env == load_policy(POLICIES / "plume3").env_config
