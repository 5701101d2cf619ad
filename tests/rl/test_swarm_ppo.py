"""Shared-parameter PPO for K pairs, campaign episodes in training, the unmeasured-pull features."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lfscan_cli.env.swarm import SwarmScanEnv
from lfscan_cli.rl import ppo as ppo_mod
from lfscan_cli.rl.features import pull_features
from lfscan_cli.rl.ppo import make_envs, make_model, train
from tests.rl.conftest import tiny_env_config, tiny_train_config

IDLE_MARK = 7.0
"""Written into vec[0] of an idle pair's observation by the test env (real values are in [-1, 1])."""


def _two_pair_config(env_steps: int = 1200, **train_kw):
    cfg = tiny_train_config(env_steps=env_steps)
    world = dataclasses.replace(cfg.env.world, size_n_vox=16, size_e_vox=12)
    env = dataclasses.replace(cfg.env, world=world, pairs=2, max_steps=30)
    ts = dataclasses.replace(cfg.train, num_envs=6, **train_kw)
    return dataclasses.replace(cfg, env=env, train=ts)


class _MarkIdle:
    """A SwarmScanEnv whose observations of idle pairs (sortie over, others still flying) carry a mark."""

    def __init__(self, env: SwarmScanEnv) -> None:
        self.env = env
        self.idle_samples = 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def _mark(self) -> None:
        self.env.obs["vec"][~self.env.live, 0] = IDLE_MARK

    def reset(self, **kw):
        out = self.env.reset(**kw)
        self._mark()
        return out

    def step(self, actions):
        out = self.env.step(actions)
        self.idle_samples += int(np.count_nonzero(~self.env.acted))
        self._mark()
        return out


def test_idle_pairs_never_enter_the_loss(monkeypatch) -> None:
    cfg = _two_pair_config(env_steps=10**6)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, rollout_steps=40, minibatches=2))
    envs = _MarkIdle(SwarmScanEnv(cfg.env, cfg.train.num_envs, 2, cfg.train.seed))
    seen = {"samples": 0, "marked": 0}
    real_loss = ppo_mod.ppo_loss

    def spy(model, enc, vec, *args, **kw):
        seen["samples"] += len(vec)
        seen["marked"] += int((vec[:, 0] == IDLE_MARK).sum())
        return real_loss(model, enc, vec, *args, **kw)

    monkeypatch.setattr(ppo_mod, "ppo_loss", spy)
    calls = {"n": 0}

    def one_update() -> bool:
        calls["n"] += 1
        return calls["n"] > 1

    result = train(cfg, envs, should_stop=one_update)
    assert result.updates == 1
    rows = cfg.train.num_envs * 2
    idle = envs.idle_samples
    assert idle > 0, "the scenario must have idle pairs for this test to mean anything"
    # Every epoch sees every active sample once, and no idle one.
    assert seen["marked"] == 0
    assert seen["samples"] == cfg.ppo.update_epochs * (40 * rows - idle)
    assert result.env_steps == 40 * rows - idle  # the step budget counts pair-steps that were flown


def test_k2_trains_end_to_end_and_writes_a_k2_policy(tmp_path) -> None:
    from lfscan_cli.rl.campaign import evaluate_campaign
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.rl.run import run_training

    cfg = _two_pair_config(env_steps=2 * 6 * 2 * 32)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, campaign_sorties=2))
    result = run_training(cfg, tmp_path / "run")
    assert result.updates >= 2 and result.episodes > 0
    pol = load_policy(tmp_path / "run" / "policy")
    assert pol.model.map_shape[0] == 4 and pol.env_config.pairs == 2  # sees the other pairs' channel
    # It flies one sortie at a time (the campaign carries the map); how it trained is recorded.
    assert pol.env_config.campaign_sorties == 1 and pol.meta["trained"]["campaign_sorties"] == 2
    camp = evaluate_campaign(pol, pol.env_config, sorties=2, worlds=2, pairs=2)
    assert camp.coverage.shape == (2, 2) and np.all(camp.coverage[:, 1] >= camp.coverage[:, 0])


@pytest.mark.parametrize("campaign", [1, 3])
def test_k2_resume_equals_uninterrupted(tmp_path, campaign: int) -> None:
    cfg = _two_pair_config(env_steps=3 * 6 * 2 * 32)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, campaign_sorties=campaign))
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    full = train(cfg, make_envs(cfg), run_dir=a)
    calls = {"n": 0}

    def stop_after_one() -> bool:
        calls["n"] += 1
        return calls["n"] > 1

    part = train(cfg, make_envs(cfg), run_dir=b, should_stop=stop_after_one)
    assert part.interrupted and part.updates == 1
    resumed = train(cfg, make_envs(cfg), run_dir=b, resume=True)
    assert resumed.updates == full.updates and resumed.env_steps == full.env_steps
    for k, v in full.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[k], v, rtol=0, atol=0)
    assert (a / "metrics.csv").read_text() == (b / "metrics.csv").read_text()


def test_training_flies_campaign_sorties_from_the_carried_over_map() -> None:
    cfg = tiny_train_config(env_steps=3 * 8 * 32)
    cfg = dataclasses.replace(
        cfg,
        env=dataclasses.replace(cfg.env, max_steps=20, campaign_sorties=3),
        train=dataclasses.replace(cfg.train, num_envs=8),
    )
    envs = make_envs(cfg)
    assert isinstance(envs, SwarmScanEnv)
    starts: list[tuple[int, float]] = []  # (sortie, coverage) of every world at the start of a sortie
    real_step = envs.step

    def step(actions):
        out = real_step(actions)
        for w in np.flatnonzero(envs.world_ended):
            starts.append((int(envs.sortie[w]), float(envs.coverage[w])))
        return out

    envs.step = step
    result = train(cfg, envs)
    assert result.updates >= 3
    later = [c for s, c in starts if s > 1]
    assert later and min(later) > 0.0, "later sorties must start from a partly measured map"
    assert any(s == 1 for s, _ in starts), "after campaign_sorties sorties a fresh campaign starts"
    assert max(s for s, _ in starts) == 3


def test_pull_points_at_the_unmeasured_volume() -> None:
    from lfscan_cli.env.observation import coarse_block_index, vec_layout
    from lfscan_cli.rl.features import _coarse_geometry

    cfg = tiny_env_config(coarse_blocks=(2, 2, 1))
    vol, centres, _ = _coarse_geometry(cfg.world.shape, cfg.coarse_blocks)
    blk = coarse_block_index(cfg)
    np.testing.assert_array_equal(vol, np.bincount(blk.reshape(-1)))
    grid = np.stack(np.meshgrid(*(np.arange(s) + 0.5 for s in cfg.world.shape), indexing="ij"), -1)
    for b in range(4):
        np.testing.assert_allclose(centres[b], grid[blk == b].mean(axis=0))
    lay = vec_layout(cfg)
    vec = np.zeros((1, lay["coarse_unmeasured"].stop), dtype=np.float32)
    vec[0, lay["coarse_unmeasured"].start + 3] = 1.0  # only the north-east block is unmeasured
    f = pull_features(vec, np.array([[1, 1, 2]]), cfg)[0]
    north, south, east, west, up, down = f[:6]
    assert north > 0 > south and east > 0 > west and f[6] > 0
    vec[0, lay["coarse_unmeasured"]] = 0.0
    assert np.all(pull_features(vec, np.array([[1, 1, 2]]), cfg) == 0.0)  # nothing left: no pull


def test_init_policy_with_appended_features_starts_as_the_source(tmp_path) -> None:
    from lfscan_cli.rl.policy import save_policy

    cfg = tiny_train_config()
    envs = make_envs(cfg)
    src = make_model(cfg, envs)
    save_policy(tmp_path / "p", src, cfg.env, cfg.network)
    net = dataclasses.replace(cfg.network, unmeasured_pull=True)
    cfg2 = dataclasses.replace(
        cfg, network=net, train=dataclasses.replace(cfg.train, init_policy=str(tmp_path / "p"))
    )
    model = make_model(cfg2, envs)
    ppo_mod.init_from_policy(model, cfg2.train.init_policy)
    m = torch.rand(5, *src.map_shape)
    v = torch.rand(5, src.vec_dim)
    extra = torch.rand(5, model.vec_dim - src.vec_dim)
    with torch.no_grad():
        a, va = src(m, v)
        b, vb = model(m, torch.cat([v, extra], dim=1))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(va, vb)


def test_init_policy_into_a_k_pair_network_starts_as_the_one_pair_source(tmp_path) -> None:
    from lfscan_cli.rl.policy import save_policy

    one = tiny_train_config()
    src = make_model(one, make_envs(one))
    save_policy(tmp_path / "p", src, one.env, one.network)
    two = _two_pair_config()
    two = dataclasses.replace(two, network=dataclasses.replace(two.network, unmeasured_pull=True))
    model = make_model(two, make_envs(two))
    assert model.map_shape[0] == src.map_shape[0] + 1
    ppo_mod.init_from_policy(model, tmp_path / "p")
    m = torch.rand(5, *src.map_shape)
    v = torch.rand(5, src.vec_dim)
    other = torch.rand(5, 1, *src.map_shape[1:])  # whatever the other pairs' channel holds
    extra = torch.rand(5, model.vec_dim - src.vec_dim)
    with torch.no_grad():
        a, va = src(m, v)
        b, vb = model(torch.cat([m, other], dim=1), torch.cat([v, extra], dim=1))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(va, vb)


def test_campaign_policy_folder_loads_and_flies_one_pair_observations() -> None:
    # The flight loop builds one pair's observation from a ScanState (3 map channels) and calls act.
    from lfscan_cli.env import BatchedScanEnv, build_observation
    from lfscan_cli.rl.policy import load_policy
    from tests.conftest import REPO_ROOT

    folder = REPO_ROOT / "policies" / "campaign"
    assert (folder / "policy.safetensors").stat().st_size < 400_000
    pol = load_policy(folder)
    assert pol.env_config.campaign_sorties == 1 and pol.network_config.unmeasured_pull
    env = BatchedScanEnv(pol.env_config, 2, 0)
    env.reset(seed=0)
    a = pol.act(build_observation(env.state, pol.env_config), env.state)
    assert a.shape == (2,) and env.action_masks()[np.arange(2), a].all()
