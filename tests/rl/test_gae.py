"""GAE kernel against a plain per-environment, per-step loop on random inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfscan_cli.rl.gae import compute_gae


def slow_gae(rewards, values, dones, last_values, gamma, lam):
    t_steps, n = rewards.shape
    adv = np.zeros((t_steps, n))
    for e in range(n):
        running = 0.0
        for t in reversed(range(t_steps)):
            nxt = last_values[e] if t == t_steps - 1 else values[t + 1, e]
            if dones[t, e]:
                delta = rewards[t, e] - values[t, e]
                running = delta
            else:
                delta = rewards[t, e] + gamma * nxt - values[t, e]
                running = delta + gamma * lam * running
            adv[t, e] = running
    return adv, adv + values


@pytest.mark.parametrize("seed", range(5))
def test_gae_matches_slow_loop(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t_steps, n = int(rng.integers(1, 40)), int(rng.integers(1, 9))
    r = rng.normal(size=(t_steps, n))
    v = rng.normal(size=(t_steps, n))
    d = rng.random((t_steps, n)) < 0.2
    last = rng.normal(size=n)
    gamma, lam = float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.0, 1.0))
    adv, ret = compute_gae(
        torch.tensor(r), torch.tensor(v), torch.tensor(d, dtype=torch.float64), torch.tensor(last), gamma, lam
    )
    adv_s, ret_s = slow_gae(r, v, d, last, gamma, lam)
    np.testing.assert_allclose(adv.numpy(), adv_s, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ret.numpy(), ret_s, rtol=1e-10, atol=1e-10)


def test_gae_lambda_one_is_discounted_return_minus_value() -> None:
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [0.2], [0.1]])
    d = torch.zeros(3, 1)
    adv, ret = compute_gae(r, v, d, torch.tensor([10.0]), gamma=0.5, lam=1.0)
    expected_ret = [1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 10, 2 + 0.5 * 3 + 0.25 * 10, 3 + 0.5 * 10]
    np.testing.assert_allclose(ret[:, 0].numpy(), expected_ret)
