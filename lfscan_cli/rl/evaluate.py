"""Evaluate a policy (learned or baseline) over seeded held-out episodes.

Held-out worlds: training envs draw their worlds from the pool `generate_world(world, world_seed +
k)`, k < world_pool_size (the config's own range, below EVAL_WORLD_SEED; `lfscan train` refuses a
range that reaches it). Evaluation episode k (k < episodes) flies its own world, world seed
`EVAL_WORLD_SEED + seed * EVAL_SEED_STRIDE + k`, from the spawn of env seed `seed * EVAL_SEED_STRIDE
+ k`, and only its first episode counts. So 100 episodes are 100 distinct worlds no training run has
seen, and every policy evaluated with the same `episodes` and `seed` flies exactly the same worlds
from the same spawn points: the numbers of two policies are directly comparable. With a fixed
`world` every episode flies that world (spawns still differ).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.env.config import EVAL_WORLD_SEED
from lfscan_cli.errors import ConfigError
from lfscan_cli.rl.policy import Policy

"""First world seed of the evaluation namespace; training world seeds stay below it."""
EVAL_SEED_STRIDE = 1_000_000
"""World seeds reserved per evaluation seed (so --seed 0 and --seed 1 use disjoint pools)."""


def eval_world_seeds(episodes: int, seed: int) -> range:
    """World seeds of the held-out episodes for evaluation seed `seed`."""
    start = EVAL_WORLD_SEED + seed * EVAL_SEED_STRIDE
    return range(start, start + episodes)


METRICS = (
    ("coverage", "mean"),
    ("reward", "mean"),
    ("steps", "mean"),
    ("collisions", "mean"),
    ("boundary_hits", "mean"),
    ("depleted", "rate"),
    ("returned_home", "rate"),
)

BOUNDS = {"coverage": (0.0, 1.0), "steps": (0.0, math.inf), "collisions": (0.0, math.inf)}
BOUNDS["boundary_hits"] = BOUNDS["collisions"]
"""Range each mean metric can take; its interval is clipped into it."""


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
                lo_b, hi_b = BOUNDS.get(name, (-math.inf, math.inf))
                out[f"{key}_mean"] = m
                # A t interval can reach past what the metric can be (coverage < 0, collisions < 0).
                out[f"{key}_ci95"] = [min(max(lo, lo_b), hi_b), min(max(hi, lo_b), hi_b)]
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
    # At k = 0 (k = n) the lower (upper) end is exactly 0 (1); computed, it is off by round-off.
    lo = 0.0 if k == 0 else min(1.0, max(0.0, centre - half))
    hi = 1.0 if k == n else min(1.0, max(0.0, centre + half))
    return lo, hi


def check_eval_args(episodes: int, seed: int) -> None:
    """Refuse an episode count or evaluation seed outside what the held-out namespace holds."""
    if episodes < 1:
        raise ConfigError(f"--episodes must be at least 1, got {episodes}")
    if episodes > EVAL_SEED_STRIDE:
        raise ConfigError(f"--episodes must be at most {EVAL_SEED_STRIDE}, got {episodes}")
    if not 0 <= seed < 1000:
        raise ConfigError(f"--seed must be in 0..999, got {seed}")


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
    """Run `episodes` held-out episodes (one world each, first episode only) and collect metrics.

    `world` (a World) fixes the map for every episode; otherwise each episode gets its own held-out
    world (see the module docstring). Episodes run `batch` at a time, stepped together.
    """
    check_eval_args(episodes, seed)
    collected: dict[str, list[np.ndarray]] = {}
    seeds = eval_world_seeds(episodes, seed)
    done_total = 0
    while done_total < episodes:
        n = min(batch, episodes - done_total)
        env_seed = seed * EVAL_SEED_STRIDE + done_total
        if world is not None:
            # Env i of a batch seeded s behaves like a single env seeded s + i.
            env: BatchedScanEnv | _WorldBatch = BatchedScanEnv(env_config, n, env_seed, world=world)
        else:
            env = _WorldBatch(env_config, seeds[done_total : done_total + n], env_seed)
        base = done_total
        part = _run_first_episodes(
            policy, env, env_seed, None if on_progress is None else (lambda k, b=base: on_progress(b + k))
        )
        if world is None:
            part["world_idx"] = np.asarray(seeds[done_total : done_total + n], dtype=np.int64)
        for k, v in part.items():
            collected.setdefault(k, []).append(v)
        done_total += n
    per_episode = {k: np.concatenate(v) for k, v in collected.items()}
    return EvalResult(policy=policy.name, episodes=episodes, seed=seed, per_episode=per_episode)


class _WorldBatch:
    """N one-pair envs, each on its own world, stepped together behind the BatchedScanEnv interface.

    A BatchedScanEnv draws each pair's world from its pool at random; evaluation wants pair k on
    world k, so each pair gets an env of its own (world k, env seed `seed + k`, the stream pair k of
    a batch seeded `seed` would have) and this class stacks their observations and states so a
    policy still sees one (N, ...) batch.
    """

    def __init__(self, env_config: EnvConfig, world_seeds: range, seed: int) -> None:
        from lfscan_cli.env.state import ScanState
        from lfscan_cli.world import generate_world

        self.envs = [
            BatchedScanEnv(env_config, 1, seed + k, world=generate_world(env_config.world, ws))
            for k, ws in enumerate(world_seeds)
        ]
        self.num_envs = n = len(self.envs)
        self.seed = seed
        first = self.envs[0]
        self.obs = {k: np.zeros((n, *v.shape[1:]), dtype=v.dtype) for k, v in first.obs.items()}
        st = first.state
        self.state = ScanState(
            occupied=np.zeros((n, *st.occupied.shape[1:]), dtype=bool),
            measured=np.zeros((n, *st.measured.shape[1:]), dtype=bool),
            leader_vox=np.zeros((n, 3), dtype=np.int64),
            follower_vox=np.zeros((n, 3), dtype=np.int64),
            bearing_idx=np.zeros(n, dtype=np.int64),
            home_vox=np.zeros((n, 3), dtype=np.int64),
            battery_frac=np.zeros((n, 2), dtype=np.float32),
            step_idx=np.zeros(n, dtype=np.int64),
            spacing_vox=st.spacing_vox,
        )
        self.reward = np.zeros(n, dtype=np.float32)
        self.terminated = np.zeros(n, dtype=bool)
        self.truncated = np.zeros(n, dtype=bool)

    def _gather(self) -> None:
        s = self.state
        for k, e in enumerate(self.envs):
            for name, v in e.obs.items():
                self.obs[name][k] = v[0]
            es = e.state
            s.occupied[k] = es.occupied[0]
            s.measured[k] = es.measured[0]
            s.leader_vox[k] = es.leader_vox[0]
            s.follower_vox[k] = es.follower_vox[0]
            s.bearing_idx[k] = es.bearing_idx[0]
            s.home_vox[k] = es.home_vox[0]
            s.battery_frac[k] = es.battery_frac[0]
            s.step_idx[k] = es.step_idx[0]

    def reset(self, *, seed: int | None = None) -> dict[str, np.ndarray]:
        base = self.seed if seed is None else seed
        for k, e in enumerate(self.envs):
            e.reset(seed=base + k)
        self._gather()
        return self.obs

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        a = np.asarray(actions)
        for k, e in enumerate(self.envs):
            _, r, term, trunc = e.step(a[k : k + 1])
            self.reward[k], self.terminated[k], self.truncated[k] = r[0], term[0], trunc[0]
        self._gather()
        return self.obs, self.reward, self.terminated, self.truncated

    def pop_episode_stats(self) -> dict[str, np.ndarray]:
        parts = []
        for k, e in enumerate(self.envs):
            st = e.pop_episode_stats()
            if len(st["env_idx"]):
                st["env_idx"] = np.full(len(st["env_idx"]), k, dtype=np.int64)
                parts.append(st)
        if not parts:
            return {}
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _run_first_episodes(
    policy: Policy, env, seed: int, on_finished: Callable[[int], None] | None = None
) -> dict[str, np.ndarray]:
    """The first episode of every pair of `env`; `on_finished(k)` whenever k of them have ended."""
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
            if on_finished is not None:
                on_finished(int(finished.sum()))
    return out
