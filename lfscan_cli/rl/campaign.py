"""Campaigns: K sorties per held-out world, fresh batteries from the same launch, the map carried over.

One battery covers about a tenth of a world's free volume; an operator covers the rest with more
sorties (or more pairs, `pairs`). `evaluate_campaign` flies every held-out world (the worlds and
launch points of `lfscan eval` with the same seed: sortie 1 of world k is episode k of `lfscan eval`
for one pair) `sorties` times in a SwarmScanEnv without auto-reset: after each sortie the measured
map is kept, batteries are full again and every pair launches where it launched first.

Results: coverage after each sortie (mean and 95 % t interval over worlds), and for 25 / 50 / 75 %
of the free volume the sorties needed (per world: the first sortie that reached it) and the
mission steps needed (env steps of the campaign, sortie after sortie, until the world's coverage
first reached it; with a fixed time per step, the wall-clock mission time).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lfscan_cli.env import actions as A
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.swarm import SwarmScanEnv, strip_bounds
from lfscan_cli.errors import ConfigError
from lfscan_cli.rl.baselines import LawnmowerPolicy
from lfscan_cli.rl.evaluate import EVAL_SEED_STRIDE, check_eval_args, eval_world_seeds, mean_ci95

TARGETS = (0.25, 0.5, 0.75)
"""Coverage fractions whose sorties (and mission steps) are reported."""
MAX_SORTIES = 100


@dataclass
class CampaignResult:
    """Coverage of every world after every sortie, and when each target was first reached."""

    policy: str
    worlds: int
    sorties: int
    pairs: int
    seed: int
    coverage: np.ndarray
    """(worlds, sorties) coverage of each world after each sortie."""
    steps_to: dict[float, np.ndarray] = field(default_factory=dict)
    """Target -> (worlds,) mission steps until the world's coverage first reached it (-1: never)."""
    sortie_steps: np.ndarray | None = None
    """(worlds, sorties) steps each sortie lasted (its longest pair)."""

    def sorties_to(self, target: float) -> np.ndarray:
        """(worlds,) the first sortie (from 1) whose end coverage reached `target`; 0 = not within the campaign."""
        hit = self.coverage >= target
        return np.where(hit.any(axis=1), hit.argmax(axis=1) + 1, 0)

    def summary(self) -> dict:
        """JSON-ready: coverage_by_sortie (mean, ci95) and sorties_to / steps_to per target."""
        by_sortie = []
        for s in range(self.sorties):
            m, lo, hi = mean_ci95(self.coverage[:, s])
            by_sortie.append({"sortie": s + 1, "mean": m, "ci95": [_clip01(lo), _clip01(hi)]})
        sorties_to, steps_to = {}, {}
        for t in TARGETS:
            key = f"{round(t * 100)}%"
            sorties_to[key] = _reach_summary(
                self.sorties_to(t).astype(np.float64), self.worlds, self.sorties + 1.0
            )
            st = self.steps_to.get(t)
            if st is not None:
                total = self.sortie_steps.sum(axis=1) if self.sortie_steps is not None else None
                beyond = float(total.max()) + 1.0 if total is not None and len(total) else 1.0
                steps_to[key] = _reach_summary(
                    np.where(st >= 0, st, 0).astype(np.float64), self.worlds, beyond
                )
        return {
            "policy": self.policy,
            "worlds": self.worlds,
            "sorties": self.sorties,
            "pairs": self.pairs,
            "seed": self.seed,
            "coverage_by_sortie": by_sortie,
            "sorties_to": sorties_to,
            "mission_steps_to": steps_to,
        }


def _clip01(x: float) -> float:
    return x if math.isnan(x) else min(max(x, 0.0), 1.0)


def _reach_summary(x: np.ndarray, worlds: int, beyond: float) -> dict:
    """x: per world the value at which a target was reached, 0 where it never was.

    `mean` and `ci95` are over all worlds, and only when every world got there: a mean over the
    worlds that did would flatter a policy that reaches the target in few (easy) worlds. Otherwise
    `mean` is None, `mean_reached` is that flattering mean (for reference) and `mean_lower_bound`
    counts each world that never got there as `beyond` (the campaign's length + 1): the true mean
    is at least that.
    """
    reached = x > 0
    k = int(reached.sum())
    out: dict = {"reached": k, "of": worlds}
    if k == worlds:
        m, lo, hi = mean_ci95(x)
        out["mean"], out["ci95"] = m, [lo, hi]
    else:
        out["mean"], out["ci95"] = None, None
    out["mean_reached"] = float(np.mean(x[reached])) if k else None
    out["mean_lower_bound"] = float(np.mean(np.where(reached, x, beyond)))
    # The median counts the worlds that never got there as beyond every value: defined while over
    # half of them got there, and comparable between policies that reach it in different worlds.
    srt = np.sort(np.where(reached, x, np.inf))
    med = float(np.median(srt)) if k * 2 > worlds else None
    out["median"] = med if med is None or math.isfinite(med) else None
    return out


def check_campaign_args(sorties: int, pairs: int) -> None:
    if not 1 <= sorties <= MAX_SORTIES:
        raise ConfigError(f"--sorties must be in 1..{MAX_SORTIES}, got {sorties}")
    if not 1 <= pairs <= 64:
        raise ConfigError(f"--pairs must be in 1..64, got {pairs}")


def policy_map_channels(policy) -> int | None:
    """Map channels a learned policy's network takes (None for baselines, which read the state)."""
    model = getattr(policy, "model", None)
    shape = getattr(model, "map_shape", None)
    return int(shape[0]) if shape is not None else None


def evaluate_campaign(
    policy,
    env_config: EnvConfig,
    *,
    sorties: int,
    worlds: int = 20,
    seed: int = 0,
    pairs: int = 1,
    on_progress: Callable[[int], None] | None = None,
) -> CampaignResult:
    """Fly `sorties` sorties of `pairs` pairs on each of `worlds` held-out worlds (module docstring).

    A learned policy trained on single-pair observations (3 map channels) sees the first three
    channels; the other pairs still reach it as obstacles in the state its action mask is built from.
    The lawnmower gets one north strip per pair. `on_progress` is called with the sorties done.
    """
    import torch

    from lfscan_cli.world import generate_world

    check_eval_args(worlds, seed)
    threads = torch.get_num_threads()
    # A few dozen rows per forward pass: one thread is several times faster than a shared pool.
    torch.set_num_threads(1)
    try:
        return _campaign(policy, env_config, generate_world, sorties, worlds, seed, pairs, on_progress)
    finally:
        torch.set_num_threads(threads)


def _campaign(
    policy, env_config, generate_world, sorties, worlds, seed, pairs, on_progress
) -> CampaignResult:
    check_campaign_args(sorties, pairs)
    cfg = env_config
    gas = getattr(cfg, "gas", None)
    if gas is not None and gas.observe:
        # SwarmScanEnv carries no plume: a gas-observing policy would fly on all-zero gas inputs.
        raise ConfigError(
            "eval --sorties/--pairs flies coverage campaigns without a plume, and this policy observes gas: "
            "evaluate its gas campaigns with benchmarks/gas_targets.py --sorties N --policies POLICY"
        )
    world_list = [generate_world(cfg.world, ws) for ws in eval_world_seeds(worlds, seed)]
    env = SwarmScanEnv(cfg, worlds, pairs, seed=seed * EVAL_SEED_STRIDE, worlds=world_list, autoreset=False)
    widx = np.arange(worlds, dtype=np.int64)
    if isinstance(policy, LawnmowerPolicy):
        x = env.config.world.size_n_vox
        bounds = [strip_bounds(x, pairs, p, cfg.separation_vox) for p in range(pairs)]
        policy.n_bounds = np.array(bounds * worlds, dtype=np.int64) if pairs > 1 else None
        policy = ResumingLawnmower(policy)
    channels = policy_map_channels(policy)
    coverage = np.zeros((worlds, sorties))
    sortie_steps = np.zeros((worlds, sorties), dtype=np.int64)
    steps_to = {t: np.full(worlds, -1, dtype=np.int64) for t in TARGETS}
    mission = np.zeros(worlds, dtype=np.int64)
    launch = None
    for s in range(sorties):
        if s == 0:
            obs = env.reset(options={"world_idx": widx})
            launch = np.concatenate([env.leader_vox, env.bearing_idx[:, None]], axis=1).reshape(
                worlds, pairs, 4
            )
        else:
            obs = env.reset(options={"world_idx": widx, "measured": env.measured(), "launch": launch})
        policy.reset(np.ones(env.num_envs, dtype=bool))
        _note_targets(env, steps_to, mission)
        while not env.world_done.all():
            view = obs if channels is None else {"map": obs["map"][:, :channels], "vec": obs["vec"]}
            actions = policy.act(view, env.state)
            flying = ~env.world_done
            obs, _, term, trunc = env.step(np.asarray(actions, dtype=np.int64))
            mission += flying
            sortie_steps[:, s] += flying
            _note_targets(env, steps_to, mission)
            done = term | trunc
            if done.any():
                policy.reset(done)
        env.pop_episode_stats()
        coverage[:, s] = env.coverage
        if on_progress is not None:
            on_progress(s + 1)
    return CampaignResult(
        policy=getattr(policy, "name", "policy"),
        worlds=worlds,
        sorties=sorties,
        pairs=pairs,
        seed=seed,
        coverage=coverage,
        steps_to=steps_to,
        sortie_steps=sortie_steps,
    )


class ResumingLawnmower:
    """The lawnmower as an operator flies it in a campaign: each sortie resumes where the last one left.

    When the sweep turns home it notes where it was and its sweep state; the next sortie first
    transits there (climb, then north/south, east/west, descend, by valid moves) and then goes on
    sweeping from that state. Without this, a map-blind sweep would fly the same lines every sortie.
    """

    name = "lawnmower"

    def __init__(self, inner: LawnmowerPolicy) -> None:
        self.inner = inner
        self.saved: dict[str, np.ndarray] | None = None
        self.target: np.ndarray | None = None  # (N, 3) voxel to transit to, or -1
        self.model = None
        self.recorded = np.zeros(0, dtype=bool)

    _STATE = ("sweep_e", "row_n", "rows_left", "layer_u")

    def reset(self, done_mask: np.ndarray) -> None:
        done = np.asarray(done_mask, dtype=bool)
        if self.saved is not None and self.target is not None and done.all():
            self.target[:] = self.saved["at"]  # a new sortie: transit to where the last one left
            self.recorded[:] = False
        self.inner.reset(done_mask)

    def act(self, obs: dict[str, np.ndarray], state) -> np.ndarray:
        from lfscan_cli.env import valid_action_mask

        inner = self.inner
        a = inner.act(obs, state)  # keeps the inner policy's bookkeeping going
        n = state.num
        if self.saved is None:
            self.saved = {k: np.zeros(n, dtype=np.int64) for k in self._STATE}
            self.saved["at"] = np.full((n, 3), -1, dtype=np.int64)
            self.target = np.full((n, 3), -1, dtype=np.int64)
            self.recorded = np.zeros(n, dtype=bool)
        assert self.target is not None
        transit = self.target[:, 0] >= 0
        if transit.any():
            mask = valid_action_mask(state, inner.env_config)
            d = self.target - state.leader_vox
            choice = np.full(n, -1, dtype=np.int64)
            # Descend only once above the target: descending while the way on is blocked would undo
            # the climb over the obstacle next step, and the pair would bob up and down until its
            # battery sends it home (every later sortie, from the same launch, the same way).
            over = (d[:, 0] == 0) & (d[:, 1] == 0)
            rules = (
                (d[:, 2] > 0, A.UP),
                (d[:, 0] > 0, A.NORTH),
                (d[:, 0] < 0, A.SOUTH),
                (d[:, 1] > 0, A.EAST),
                (d[:, 1] < 0, A.WEST),
                ((d[:, 2] < 0) & over, A.DOWN),
                (d.any(axis=1), A.UP),  # blocked on the way: climb over it
            )
            for cond, act in rules:
                pick = (choice < 0) & cond & mask[:, act]
                choice[pick] = act
            # Above the target with the way down blocked (the follower's bearing may differ from when
            # the sweep left): resume the sweep here; its own rule takes it back down to the layer.
            arrived = transit & (~d.any(axis=1) | (over & (d[:, 2] < 0) & ~mask[:, A.DOWN]))
            stuck = transit & (choice < 0) & ~arrived
            # The sweep goes on from where it was; also when the way there is boxed in (the sweep then
            # works its way back from here, instead of re-flying the first sortie's lines).
            resume = arrived | stuck
            if resume.any():
                for k in self._STATE:
                    getattr(inner, k)[resume] = self.saved[k][resume]
                inner.prev[resume] = -1
            self.target[arrived | stuck] = -1
            going = transit & ~arrived & ~stuck & ~(a == A.RETURN)
            a = np.where(going, choice, a)
        # Where the sweep turns home (not in transit): note the place and state for the next sortie.
        # Only the sortie's first return counts: a pair that landed stays idle while the others fly,
        # and the policy still answers for it (the env ignores those actions).
        home = (a == A.RETURN) & (self.target[:, 0] < 0) & ~self.recorded
        self.recorded |= a == A.RETURN
        if home.any():
            self.saved["at"][home] = state.leader_vox[home]
            for k in self._STATE:
                self.saved[k][home] = getattr(inner, k)[home]
        return a


def _note_targets(env: SwarmScanEnv, steps_to: dict[float, np.ndarray], mission: np.ndarray) -> None:
    cov = env.coverage
    for t, arr in steps_to.items():
        first = (arr < 0) & (cov >= t)
        arr[first] = mission[first]
