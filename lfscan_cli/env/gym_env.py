"""Gymnasium adapters: the single env and the batched VectorEnv over BatchedScanEnv.

Registered as `lfscan/LeaderFollowerScan-v0` on `import lfscan_cli.env`. Without importing lfscan
first, use `gymnasium.make("lfscan_cli.env:lfscan/LeaderFollowerScan-v0")` (gymnasium 1.x has no
plugin entry points, so the module prefix is the import-free route).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from lfscan_cli.env.batched import EPISODE_STAT_KEYS, BatchedScanEnv
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.errors import EnvError
from lfscan_cli.world.grid import World, load_world

ENV_ID = "lfscan/LeaderFollowerScan-v0"


def _resolve(config: EnvConfig | dict | None, world: World | str | None) -> tuple[EnvConfig, World | None]:
    if config is None:
        cfg = EnvConfig()
    elif isinstance(config, EnvConfig):
        cfg = config
    elif isinstance(config, dict):
        from lfscan_cli.config import from_dict

        cfg = from_dict(EnvConfig, config, where="env")
    else:
        raise EnvError(f"config must be an EnvConfig or a dict, got {type(config).__name__}")
    w = load_world(world) if isinstance(world, str) else world
    return cfg, w


def _stats_info(stats: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    return {k: stats[k][i].item() for k in EPISODE_STAT_KEYS if k != "env_idx"}


class LeaderFollowerScanEnv(gym.Env):
    """One leader-follower pair (gymnasium.Env); see BatchedScanEnv for spaces, rewards and episode end.

    Reset/step follow gymnasium's single-env API. Seeding `reset(seed=s)` gives exactly pair i = 0 of
    a BatchedScanEnv seeded s, and `reset()` after an episode continues the same stream, so a
    SyncVectorEnv of these seeded s, s+1, ... equals one BatchedScanEnv seeded s. At episode end the
    info holds the episode metrics (coverage, reward, steps, collisions, boundary_hits, batteries,
    depleted, returned_home, ...).
    """

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | dict | None = None, world: World | str | None = None) -> None:
        cfg, w = _resolve(config, world)
        self._env = BatchedScanEnv(cfg, num_envs=1, seed=None, world=w)
        self.config = self._env.config
        self.observation_space = self._env.single_observation_space
        self.action_space = self._env.single_action_space
        self._pending: dict[str, np.ndarray] | None = None
        self._needs_reset = True

    @property
    def batched(self) -> BatchedScanEnv:
        """The underlying BatchedScanEnv with N = 1."""
        return self._env

    def _copy_obs(self, src: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"map": src["map"][0].copy(), "vec": src["vec"][0].copy()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            obs = self._copy_obs(self._env.reset(seed=int(seed)))
        elif self._pending is not None:
            # The batched env already auto-reset into the next episode of the same stream.
            obs = self._pending
        else:
            if not self._env._seeded:
                self._env.reset(seed=int(self.np_random.integers(0, 2**62)))
                obs = self._copy_obs(self._env.obs)
            else:
                obs = self._copy_obs(self._env.reset())
        self._pending = None
        self._needs_reset = False
        return obs, {}

    def step(self, action):
        if self._needs_reset:
            raise EnvError("the episode has ended (or never started): call reset() first")
        a = np.asarray(action)
        if a.shape not in ((), (1,)) or a.dtype.kind not in "iu":
            raise EnvError(f"action must be one integer in 0..8, got {action!r}")
        obs, rew, term, trunc = self._env.step(a.reshape(1))
        terminated, truncated = bool(term[0]), bool(trunc[0])
        info: dict[str, Any] = {}
        if terminated or truncated:
            out = self._copy_obs(self._env.final_obs)
            self._pending = self._copy_obs(obs)
            info = _stats_info(self._env.pop_episode_stats(), 0)
            self._needs_reset = True
        else:
            out = self._copy_obs(obs)
        return out, float(rew[0]), terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        """(9,) bool: actions that are not blocked now (for maskable policies)."""
        return self._env.action_masks()[0]


class LeaderFollowerScanVectorEnv(VectorEnv):
    """gymnasium VectorEnv over BatchedScanEnv (autoreset mode SAME_STEP).

    When pairs finish, infos hold `final_obs` (object array of per-pair obs dicts, None elsewhere),
    `final_info` (per-key arrays of the episode metrics) and their `_final_obs` / `_final_info` masks.
    With `copy=False` the returned observation arrays are the env's buffers (overwritten each step).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        config: EnvConfig | dict | None = None,
        world: World | str | None = None,
        seed: int | None = None,
        copy: bool = True,
        **kwargs: Any,
    ) -> None:
        kwargs.pop("max_episode_steps", None)  # episodes are truncated by config.max_steps
        if kwargs:
            raise EnvError(f"unknown argument(s): {', '.join(sorted(kwargs))}")
        cfg, w = _resolve(config, world)
        self.env = BatchedScanEnv(cfg, num_envs=num_envs, seed=seed, world=w)
        self.num_envs = self.env.num_envs
        self.single_observation_space = self.env.single_observation_space
        self.single_action_space = self.env.single_action_space
        self.observation_space = self.env.observation_space
        self.action_space = self.env.action_space
        self.copy = copy

    def _out(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.copy:
            return {"map": obs["map"].copy(), "vec": obs["vec"].copy()}
        return obs

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if isinstance(seed, list | tuple):
            if len(seed) != self.num_envs or any(s != seed[0] + i for i, s in enumerate(seed)):
                raise EnvError("per-env seeds must be consecutive (s, s+1, ...); pass one int")
            seed = seed[0]
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        return self._out(self.env.reset(seed=seed)), {}

    def step(self, actions):
        obs, rew, term, trunc = self.env.step(actions)
        infos: dict[str, Any] = {}
        mask = self.env.final_mask
        if mask.any():
            rows = np.flatnonzero(mask)
            final = np.full(self.num_envs, None, dtype=object)
            fo = self.env.final_obs
            for i in rows:  # only finished pairs, a handful per step
                final[i] = {"map": fo["map"][i].copy(), "vec": fo["vec"][i].copy()}
            stats = self.env.pop_episode_stats()
            fi: dict[str, Any] = {}
            for k in EPISODE_STAT_KEYS:
                if k == "env_idx":
                    continue
                arr = np.zeros(self.num_envs, dtype=stats[k].dtype)
                arr[stats["env_idx"]] = stats[k]
                fi[k] = arr
                fi["_" + k] = mask.copy()
            infos = {
                "final_obs": final,
                "_final_obs": mask.copy(),
                "final_info": fi,
                "_final_info": mask.copy(),
            }
        return self._out(obs), rew.copy(), term.copy(), trunc.copy(), infos


def make_vector_env(num_envs: int = 1, **kwargs: Any) -> LeaderFollowerScanVectorEnv:
    """The vector entry point gymnasium.make_vec calls."""
    return LeaderFollowerScanVectorEnv(num_envs=num_envs, **kwargs)


def register() -> None:
    """Register lfscan/LeaderFollowerScan-v0 with gymnasium (idempotent)."""
    if ENV_ID in gym.registry:
        return
    gym.register(
        id=ENV_ID,
        entry_point="lfscan_cli.env.gym_env:LeaderFollowerScanEnv",
        vector_entry_point="lfscan_cli.env.gym_env:make_vector_env",
    )
