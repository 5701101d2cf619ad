"""What a training run writes while it trains: metrics.csv, updates.csv and TensorBoard events.

`UpdateStats` is the health of one PPO update as CleanRL logs it; `RunLog` owns the run folder's
log files (one kind of line end, cut back to the checkpoint on resume).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import TrainError

METRIC_COLUMNS = ("episode", "env_steps", "reward", "coverage", "length", "collisions", "returned")
"""Columns of metrics.csv, one row per finished episode (env_steps: when it finished)."""

UPDATE_COLUMNS = (
    "update",
    "env_steps",
    "episodes",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "old_approx_kl",
    "clipfrac",
    "explained_variance",
    "learning_rate",
    "epochs",
    "rollout_steps",
    "steps_per_s",
    "wall_s",
)
"""Columns of updates.csv, one row per PPO update (the health CleanRL logs, plus where it happened)."""


@dataclass
class UpdateStats:
    """The health of one PPO update: losses and statistics averaged over its minibatches."""

    update: int
    """1-based update number."""
    env_steps: int
    """Env steps (all environments) when the update ran."""
    episodes: int
    """Episodes finished when the update ran."""
    policy_loss: float
    """Clipped surrogate loss."""
    value_loss: float
    """0.5 x squared error of the value head (scaled rewards)."""
    entropy: float
    """Mean policy entropy over the valid actions, nats."""
    approx_kl: float
    """KL(old || new) estimate ((r - 1) - log r), the one target_kl watches."""
    old_approx_kl: float
    """The plain estimate -log r, for comparison."""
    clipfrac: float
    """Fraction of samples whose ratio left [1 - clip, 1 + clip]."""
    explained_variance: float
    """1 - Var(returns - values) / Var(returns) of the rollout (1 = the value head explains all)."""
    learning_rate: float
    """Adam's learning rate during the update."""
    epochs: int
    """Epochs run (fewer than update_epochs when target_kl stopped the update)."""
    rollout_steps: int
    """Steps per environment in this rollout (the last one may be cut at the budget)."""
    steps_per_s: float
    """Env steps per wall second since the run (or resume) started."""
    wall_s: float
    """Wall seconds of the run so far (resumed runs included)."""

    def row(self) -> list[Any]:
        return [_fmt(getattr(self, c)) for c in UPDATE_COLUMNS]


def _fmt(x: Any) -> Any:
    return f"{x:.6g}" if isinstance(x, float) else x


class RunLog:
    """The run folder's logs: metrics.csv (episodes), updates.csv (updates), TensorBoard events.

    CSV files are written with one kind of line end ("\\n"). On resume each is cut back to what the
    checkpoint had seen, so a resumed run continues them where it stopped (TensorBoard: purge_step).
    """

    def __init__(self, run_dir: Path, tensorboard: bool) -> None:
        self.run_dir = run_dir
        self.tensorboard = tensorboard
        self._files: list[Any] = []
        self._tb: Any = None
        self._rollout: list[tuple[float, float, int]] = []

    def open(self, resume: bool, episodes: int, updates: int, env_steps: int) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._metrics = self._csv("metrics.csv", METRIC_COLUMNS, episodes if resume else None)
        self._updates = self._csv("updates.csv", UPDATE_COLUMNS, updates if resume else None)
        if self.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(
                log_dir=str(self.run_dir / "tb"), purge_step=env_steps if resume else None, flush_secs=30
            )

    def _csv(self, name: str, columns: tuple[str, ...], keep_rows: int | None) -> Any:
        path = self.run_dir / name
        if keep_rows is None:
            path.write_text(",".join(columns) + "\n")
        else:
            _truncate_csv(path, keep_rows, columns)
        f = path.open("a", newline="")
        self._files.append(f)
        return csv.writer(f, lineterminator="\n")

    def episode(self, number: int, env_steps: int, stats: dict[str, np.ndarray], i: int) -> None:
        reward, coverage = float(stats["reward"][i]), float(stats["coverage"][i])
        self._metrics.writerow(
            [
                number,
                env_steps,
                f"{reward:.6g}",
                f"{coverage:.6g}",
                int(stats["steps"][i]),
                int(stats["collisions"][i]),
                int(bool(stats["returned_home"][i])),
            ]
        )
        self._rollout.append((reward, coverage, int(stats["steps"][i])))

    def update(self, u: UpdateStats) -> None:
        self._updates.writerow(u.row())
        if self._tb is not None and self._rollout:
            # Episodes as the means of those that ended in this rollout (a scalar per episode costs
            # ~90 us, which early in training, with many short episodes, is several % of the run).
            for k, name in enumerate(("episodic_return", "coverage", "episodic_length")):
                self._tb.add_scalar(
                    f"charts/{name}", float(np.mean([e[k] for e in self._rollout])), u.env_steps
                )
        self._rollout.clear()
        if self._tb is not None:
            for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "old_approx_kl", "clipfrac"):
                self._tb.add_scalar(f"losses/{key}", getattr(u, key), u.env_steps)
            self._tb.add_scalar("losses/explained_variance", u.explained_variance, u.env_steps)
            self._tb.add_scalar("charts/learning_rate", u.learning_rate, u.env_steps)
            self._tb.add_scalar("charts/SPS", u.steps_per_s, u.env_steps)
            self._tb.add_scalar("charts/epochs", u.epochs, u.env_steps)

    def flush(self) -> None:
        for f in self._files:
            f.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        for f in self._files:
            try:
                f.close()
            except OSError:
                pass  # a full disk: the error that matters was raised already
        if self._tb is not None:
            try:
                self._tb.close()
            except OSError:
                pass


def _truncate_csv(path: Path, rows: int, columns: tuple[str, ...]) -> None:
    """Keep the header and the first `rows` rows, so a resumed run appends where it stopped."""
    if not path.exists():
        if path.name == "metrics.csv":
            raise TrainError(f"{path} is missing; cannot resume this run")
        path.write_text(",".join(columns) + "\n")  # a run from before updates.csv existed
        return
    lines = path.read_text().splitlines()
    path.write_text("".join(line + "\n" for line in lines[: rows + 1]))
