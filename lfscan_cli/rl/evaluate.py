"""Evaluate a policy (learned or baseline) over seeded held-out episodes.

Held-out worlds: the env draws each episode's world from a pool `generate_world(world, world_seed
+ k)`, k < world_pool_size. Training uses the config's own range (by default world seeds 0..63);
evaluation replaces it with `EVAL_WORLD_SEED + seed * EVAL_SEED_STRIDE + k`, k < episodes, and
training configs are refused if their range reaches EVAL_WORLD_SEED, so evaluation never flies a
training world. Each of the `episodes` environments (env seed `seed`) runs its first episode only,
so every policy evaluated with the same `episodes` and `seed` flies exactly the same worlds from
the same spawn points, and the numbers of two policies are directly comparable. Worlds are drawn
from the held-out pool with replacement (about 63 distinct worlds per 100 episodes); the result
reports how many were distinct.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.errors import ConfigError
from lfscan_cli.rl.policy import Policy

EVAL_WORLD_SEED = 1_000_000_000
"""First world seed of the evaluation namespace; training world seeds stay below it."""
EVAL_SEED_STRIDE = 1_000_000
"""World seeds reserved per evaluation seed (so --seed 0 and --seed 1 use disjoint pools)."""


def eval_env_config(env_config: EnvConfig, episodes: int, seed: int) -> EnvConfig:
    """The env config with its world pool moved to the held-out range for `seed`."""
    return dataclasses.replace(
        env_config,
        procedural=True,
        world_seed=EVAL_WORLD_SEED + seed * EVAL_SEED_STRIDE,
        world_pool_size=max(1, min(episodes, EVAL_SEED_STRIDE)),
    )


METRICS = (
    ("coverage", "mean"),
    ("reward", "mean"),
    ("steps", "mean"),
    ("collisions", "mean"),
    ("boundary_hits", "mean"),
    ("depleted", "rate"),
    ("returned_home", "rate"),
)


@dataclass
class EvalResult:
    """Per-episode results of an evaluation (arrays of length `episodes`)."""

    policy: str
    episodes: int
    seed: int
    per_episode: dict[str, np.ndarray]

    def summary(self) -> dict[str, float | list[float] | int | str]:
        """Means with 95% intervals (t for means, Wilson for rates); keys `<metric>_mean`, `_ci95`."""
        out: dict[str, float | list[float] | int | str] = {
            "policy": self.policy,
            "episodes": self.episodes,
            "seed": self.seed,
            "distinct_worlds": int(len(np.unique(self.per_episode["world_idx"]))),
        }
        for name, kind in METRICS:
            x = self.per_episode[name].astype(np.float64)
            key = {"returned_home": "returned", "depleted": "depleted"}.get(name, name)
            if kind == "rate":
                lo, hi = wilson_ci95(int(x.sum()), len(x))
                out[f"{key}_rate"] = float(x.mean())
                out[f"{key}_ci95"] = [lo, hi]
            else:
                m, lo, hi = mean_ci95(x)
                out[f"{key}_mean"] = m
                out[f"{key}_ci95"] = [lo, hi]
        return out


def mean_ci95(x: np.ndarray) -> tuple[float, float, float]:
    """Mean and the two-sided 95% Student-t confidence interval of the mean."""
    n = len(x)
    m = float(np.mean(x))
    if n < 2:
        return m, float("nan"), float("nan")
    half = float(sps.t.ppf(0.975, n - 1) * np.std(x, ddof=1) / math.sqrt(n))
    return m, m - half, m + half


def wilson_ci95(k: int, n: int) -> tuple[float, float]:
    """Wilson score 95% interval of a proportion k/n (sensible at 0 and 1, unlike the normal one)."""
    if n == 0:
        return float("nan"), float("nan")
    z = 1.959963984540054
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def evaluate(
    policy: Policy,
    env_config: EnvConfig,
    *,
    episodes: int = 100,
    seed: int = 0,
    world: object | None = None,
    batch: int = 100,
    on_progress: Callable[[int], None] | None = None,
) -> EvalResult:
    """Run `episodes` held-out episodes (the first episode of each environment) and collect metrics.

    `world` (a World) fixes the map for every episode; otherwise worlds come from the held-out pool
    (see the module docstring). Episodes run in batches of `batch` environments.
    """
    if episodes < 1:
        raise ConfigError("--episodes must be at least 1")
    if not 0 <= seed < 1000:
        raise ConfigError("--seed must be in 0..999")
    cfg = env_config if world is not None else eval_env_config(env_config, episodes, seed)
    collected: dict[str, list[np.ndarray]] = {}
    done_total = 0
    while done_total < episodes:
        n = min(batch, episodes - done_total)
        # Env i of a batch seeded s behaves like a single env seeded s + i: chunks continue the seeds.
        env_seed = seed * EVAL_SEED_STRIDE + done_total
        env = BatchedScanEnv(cfg, n, env_seed, world=world)
        part = _run_first_episodes(policy, env, env_seed)
        for k, v in part.items():
            collected.setdefault(k, []).append(v)
        done_total += n
        if on_progress is not None:
            on_progress(done_total)
    per_episode = {k: np.concatenate(v) for k, v in collected.items()}
    return EvalResult(policy=policy.name, episodes=episodes, seed=seed, per_episode=per_episode)


def _run_first_episodes(policy: Policy, env: BatchedScanEnv, seed: int) -> dict[str, np.ndarray]:
    n = env.num_envs
    obs = env.reset(seed=seed)
    policy.reset(np.ones(n, dtype=bool))
    finished = np.zeros(n, dtype=bool)
    out: dict[str, np.ndarray] = {}
    while not finished.all():
        actions = policy.act(obs, env.state)
        obs, _, terminated, truncated = env.step(actions)
        done = terminated | truncated
        if done.any():
            stats = env.pop_episode_stats()
            idx = stats["env_idx"].astype(np.int64)
            first = ~finished[idx]
            for k, v in stats.items():
                if k not in out:
                    out[k] = np.zeros(n, dtype=v.dtype)
                out[k][idx[first]] = v[first]
            finished[idx] = True
            policy.reset(done)
    return out
