"""PettingZoo ParallelEnv adapter: one world, K leader-follower pairs as K agents (SwarmScanEnv, N = 1).

PettingZoo is to several agents what gymnasium is to one: RLlib, BenchMARL, TorchRL and
SuperSuit read this interface. Agents are "pair_1" .. "pair_K" (pair p flies the vehicles with
system ids 2p-1 and 2p in `lfscan fly --pairs`). Each agent's observation and action space are
SwarmScanEnv's single-pair spaces. An agent leaves `agents` when its sortie ends (terminated:
returned home or battery depleted; truncated: step limit); when the last one has left, the episode
is over and `reset` starts the next (a new world draw, an empty map). `pettingzoo` is an optional
dependency (in the `test` and `swarm` extras).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.swarm import SwarmScanEnv
from lfscan_cli.world.grid import World

RESET_OPTIONS = ("world_idx", "measured", "launch")
"""The reset options passed on to SwarmScanEnv (with the world axis of length 1 added)."""


class LeaderFollowerSwarmParallelEnv(ParallelEnv):
    """K pairs in one world sharing a measured map; see SwarmScanEnv for dynamics and rewards.

    `reset(seed=, options=)`: options `world_idx` (int), `measured` (X, Y, Z) bool, `launch`
    (K, 4) are SwarmScanEnv's for the one world; other keys are ignored (PettingZoo's API test
    passes its own). Infos at a sortie's end hold its metrics (coverage of the world, reward,
    steps, collisions, separation blocks, ...).
    """

    metadata = {"name": "lfscan_swarm_v0", "render_modes": []}
    render_mode = None

    def __init__(
        self, config: EnvConfig | None = None, pairs: int | None = None, world: World | None = None
    ) -> None:
        self._env = SwarmScanEnv(
            config, 1, pairs, seed=None, worlds=[world] if world is not None else None, autoreset=False
        )
        self.config = self._env.config
        k = self._env.pairs
        self.possible_agents = [f"pair_{p + 1}" for p in range(k)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}

    @functools.cache  # noqa: B019 - one space object per agent, as the API asks
    def observation_space(self, agent: str):
        return self._env.single_observation_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str):
        return self._env.single_action_space

    def _obs(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        o = self._env.obs
        return {
            a: {"map": o["map"][self._index[a]].copy(), "vec": o["vec"][self._index[a]].copy()}
            for a in agents
        }

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        opts: dict[str, Any] = {}
        for key in RESET_OPTIONS:
            if options and key in options:
                opts[key] = np.asarray(options[key])[None]
        self._env.reset(seed=seed, options=opts or None)
        self.agents = list(self.possible_agents)
        return self._obs(self.agents), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        acting = list(self.agents)
        a = np.zeros(self._env.num_envs, dtype=np.int64)
        for agent in acting:
            if agent not in actions:
                raise KeyError(f"no action for live agent {agent!r}")
            a[self._index[agent]] = int(actions[agent])
        _, rew, term, trunc = self._env.step(a)
        stats = self._env.pop_episode_stats()
        ended = {int(r): i for i, r in enumerate(stats["env_idx"])}
        infos: dict[str, dict] = {}
        for agent in acting:
            i = self._index[agent]
            j = ended.get(i)
            infos[agent] = {} if j is None else {k: v[j].item() for k, v in stats.items() if k != "env_idx"}
        obs = self._obs(acting)
        rewards = {ag: float(rew[self._index[ag]]) for ag in acting}
        terminations = {ag: bool(term[self._index[ag]]) for ag in acting}
        truncations = {ag: bool(trunc[self._index[ag]]) for ag in acting}
        self.agents = [ag for ag in acting if not (terminations[ag] or truncations[ag])]
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The world's measured map (X, Y, Z) bool: what all agents share (for centralised critics)."""
        return self._env.measured()[0]

    def close(self) -> None:
        """Nothing to release."""
