"""The shipped plume-search policy (policies/plume2): loads, reads the frame features, acts, starts as its source."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from lfscan_cli.env import BatchedScanEnv

POLICIES = Path(__file__).resolve().parents[2] / "policies"


def test_plume2_loads_and_acts_on_its_env():
    from lfscan_cli.rl.policy import load_policy

    pol = load_policy(POLICIES / "plume2")
    cfg = pol.env_config
    g = cfg.gas
    assert g is not None and g.observe and g.observe_frame and g.episode.randomize
    assert g.r_gas_found > 0 and g.r_gas_high > 0
    env = BatchedScanEnv(dataclasses.replace(cfg, world_pool_size=2), num_envs=3, seed=0)
    obs = env.reset()
    assert obs["vec"].shape == (3, 77)
    for _ in range(5):
        a = pol.act(obs, env.state)
        assert a.shape == (3,) and (a >= 0).all() and (a < 9).all()
        obs, *_ = env.step(a)


def test_fine_tuning_plume_into_the_frame_config_starts_as_plume():
    """[train] init_policy = policies/plume on the plume2 config: the 3 frame inputs start at zero, so
    the network's logits and value are policies/plume's whatever the frame features hold."""
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.rl.ppo import init_from_policy

    src = load_policy(POLICIES / "plume").model
    model = load_policy(POLICIES / "plume2").model  # the plume2 network shape (vec 77)
    assert model.vec_dim == src.vec_dim + 3
    init_from_policy(model, POLICIES / "plume")
    gen = torch.Generator().manual_seed(0)
    m = (torch.rand(4, *src.map_shape, generator=gen) > 0.7).float()
    v = torch.rand(4, src.vec_dim, generator=gen)
    frame = torch.rand(4, 3, generator=gen)
    with torch.no_grad():
        a, va = src(m, v)
        b, vb = model(m, torch.cat([v, frame], dim=1))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(va, vb)
    assert not np.allclose(load_policy(POLICIES / "plume2").model(m, torch.cat([v, frame], 1))[0].detach(), a)
