"""The PettingZoo adapter passes PettingZoo's own parallel API test and matches SwarmScanEnv."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from lfscan_cli.env.pettingzoo_env import LeaderFollowerSwarmParallelEnv  # noqa: E402
from lfscan_cli.env.swarm import SwarmScanEnv  # noqa: E402
from tests.env.conftest import small_config  # noqa: E402


@pytest.mark.parametrize("pairs", [1, 3])
def test_parallel_api_test(pairs: int) -> None:
    env = LeaderFollowerSwarmParallelEnv(small_config(max_steps=30), pairs=pairs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports agent bookkeeping slips as warnings
        parallel_api_test(env, num_cycles=200)


def test_parallel_seed_test() -> None:
    parallel_seed_test(lambda: LeaderFollowerSwarmParallelEnv(small_config(max_steps=20), pairs=2))


def test_agents_are_the_swarm_envs_rows() -> None:
    cfg = small_config(max_steps=15)
    pz = LeaderFollowerSwarmParallelEnv(cfg, pairs=2)
    sw = SwarmScanEnv(cfg, 1, 2, seed=7, autoreset=False)
    obs, _ = pz.reset(seed=7)
    ref = sw.reset()
    rng = np.random.default_rng(0)
    while pz.agents:
        for a in pz.agents:
            i = int(a.split("_")[1]) - 1
            np.testing.assert_array_equal(obs[a]["map"], ref["map"][i])
        acts = rng.integers(0, 8, size=2)
        obs, rew, term, trunc, infos = pz.step({a: int(acts[int(a.split("_")[1]) - 1]) for a in pz.agents})
        ref, r, _, _ = sw.step(acts)
        for a in rew:
            assert rew[a] == pytest.approx(float(r[int(a.split("_")[1]) - 1]))
            if term[a] or trunc[a]:
                assert 0.0 < infos[a]["coverage"] <= 1.0
    assert pz.state().shape == cfg.world.shape
