"""Generalised advantage estimation (Schulman et al. 2016), vectorised over environments."""

from __future__ import annotations

import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    last_values: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns for a rollout of T steps in N environments.

    `rewards`, `values`, `dones` are (T, N): reward of step t, value of the observation step t acted
    on, and 1.0 where step t ended the episode (terminated or truncated; the env then auto-resets,
    so the value after it belongs to a new episode and is not bootstrapped). `last_values` (N,) is the
    value of the observation after the last step. Returns (advantages, returns), both (T, N).
    """
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last_adv = torch.zeros_like(last_values)
    next_values = last_values
    for t in range(steps - 1, -1, -1):
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_values * not_done - values[t]
        last_adv = delta + gamma * lam * not_done * last_adv
        advantages[t] = last_adv
        next_values = values[t]
    return advantages, advantages + values
