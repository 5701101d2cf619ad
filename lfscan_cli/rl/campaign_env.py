"""Campaign episodes for training: sorties that start from the map the earlier sorties measured.

`CampaignEnvs` wraps a SwarmScanEnv (no auto-reset) of N worlds x K pairs behind the interface the
PPO loop uses (`obs`, `step`, `state`, `acted`, `pop_episode_stats`, `snapshot`/`restore`). The
N worlds fly their campaigns in step: when every world's sortie has ended, all of them start the
next sortie at once with fresh batteries from the launch points of their first sortie and the
measured map carried over; after `sorties` sorties each world starts a new campaign (a fresh world
from the pool, fresh spawns, nothing measured). This is what `lfscan eval --sorties` flies, so
training sees the maps of later sorties as its own policy leaves them.

A world whose sortie has ended waits (its rows are idle, `acted` False, their samples leave the
PPO batch) until the slowest world of the batch is home; sorties last about the same (the battery
ends them), so little is lost.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lfscan_cli.env.config import EnvConfig
from lfscan_cli.errors import EnvError


class CampaignEnvs:
    """N worlds x K pairs flying campaigns of `sorties` sorties each, the map carried over (module doc)."""

    def __init__(self, config: EnvConfig, num_worlds: int, pairs: int, seed: int, sorties: int) -> None:
        from lfscan_cli.env.swarm import SwarmScanEnv

        if sorties < 1:
            raise EnvError(f"campaign sorties must be at least 1, got {sorties}")
        self.env = SwarmScanEnv(config, num_worlds, pairs, seed, autoreset=False)
        self.sorties = int(sorties)
        self.config = self.env.config
        self.num_envs = self.env.num_envs
        self.num_worlds = self.env.num_worlds
        self.pairs = self.env.pairs
        self.observation_space = self.env.observation_space
        self.action_space = self.env.action_space
        self.sortie = 0
        """Sortie (from 0) the worlds are flying in their current campaign."""
        self.launch = np.zeros((self.num_worlds, self.pairs, 4), dtype=np.int64)
        self._pending: list[dict[str, np.ndarray]] = []
        self.sorties_started = 0
        """Sorties started since the first reset (all worlds together), for tests and logs."""

    @property
    def obs(self) -> dict[str, np.ndarray]:
        return self.env.obs

    @property
    def acted(self) -> np.ndarray:
        return self.env.acted

    @property
    def state(self):
        return self.env.state

    @property
    def coverage(self) -> np.ndarray:
        return self.env.coverage

    def action_masks(self) -> np.ndarray:
        return self.env.action_masks()

    def reset(self, *, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start a new campaign in every world (sortie 0: fresh worlds, nothing measured)."""
        self.env.reset(seed=seed)
        self._pending.clear()
        self._note_launch()
        self.sortie = 0
        self.sorties_started = 1
        return self.env.obs

    def step(self, actions) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """Step every flying pair; when all worlds are done, start the next sortie (or campaign)."""
        obs, reward, term, trunc = self.env.step(actions)
        if self.env.world_done.all():
            if self.sortie + 1 < self.sorties:
                self.sortie += 1
                options = {
                    "world_idx": self.env.world_idx.copy(),
                    "measured": self.env.measured(),
                    "launch": self.launch,
                }
                self._restart(options)
            else:
                self.sortie = 0
                self._restart(None)
                self._note_launch()
            self.sorties_started += 1
        return self.env.obs, reward, term, trunc

    def _restart(self, options: dict | None) -> None:
        # reset() clears the env's queue of finished sorties' stats: keep the ones not popped yet.
        self._pending.append(self.env.pop_episode_stats())
        self.env.reset(options=options)

    def _note_launch(self) -> None:
        e = self.env
        self.launch[:] = np.concatenate([e.leader_vox, e.bearing_idx[:, None]], axis=1).reshape(
            self.num_worlds, self.pairs, 4
        )

    def pop_episode_stats(self) -> dict[str, np.ndarray]:
        """Metrics of the sorties ended since the last call (SwarmScanEnv's, one row per pair)."""
        parts = [*self._pending, self.env.pop_episode_stats()]
        self._pending.clear()
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[-1]}

    def snapshot(self) -> dict[str, Any]:
        """The SwarmScanEnv's snapshot plus the campaign's launch points and sortie counters (pop the
        episode stats first, as training does before a checkpoint)."""
        out = dict(self.env.snapshot())
        out["campaign.launch"] = self.launch.copy()
        out["campaign.counters"] = np.array([self.sortie, self.sorties_started], dtype=np.int64)
        return out

    def restore(self, snapshot: dict[str, Any]) -> None:
        launch, counters = snapshot.get("campaign.launch"), snapshot.get("campaign.counters")
        if not isinstance(launch, np.ndarray) or launch.shape != self.launch.shape:
            raise EnvError("the env snapshot lacks the campaign's launch points (or has another shape)")
        if not isinstance(counters, np.ndarray) or counters.shape != (2,):
            raise EnvError("the env snapshot lacks the campaign's sortie counters")
        if not 0 <= int(counters[0]) < self.sorties:
            raise EnvError(f"the env snapshot's campaign sortie {int(counters[0])} is not below {self.sorties}")
        inner = {k: v for k, v in snapshot.items() if not k.startswith("campaign.")}
        self.env.restore(inner)
        self.launch[:] = launch
        self.sortie, self.sorties_started = int(counters[0]), int(counters[1])
