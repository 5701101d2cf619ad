"""Training runs on disk: config from TOML + overrides, the run folder, resume, the final policy.

A run folder holds `config.json` (the full TrainConfig it ran with), `metrics.csv` (one row per
finished episode), `checkpoint.safetensors` (latest checkpoint, written atomically) and, when the
budget is spent, `policy/` (a policy folder for `lfscan eval` and `lfscan fly`) and `summary.json`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lfscan_cli.atomic import atomic_write_json
from lfscan_cli.config import from_dict, load_toml, replace, to_dict
from lfscan_cli.env import EnvConfig
from lfscan_cli.env.config import WorldConfig
from lfscan_cli.errors import ConfigError, TrainError
from lfscan_cli.rl.checkpoint import CHECKPOINT_NAME
from lfscan_cli.rl.network import NetworkConfig
from lfscan_cli.rl.policy import save_policy
from lfscan_cli.rl.ppo import PPOConfig, Progress, TrainConfig, TrainResult, TrainSettings, train

TABLES = ("world", "env", "ppo", "network", "train")


def train_config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """TrainConfig from the tables [world], [env], [ppo], [network], [train] (all optional).

    Each table is read under its own name, so an error names the table the user wrote ([world],
    not the nested [env.world] it ends up in).
    """
    unknown = sorted(set(data) - set(TABLES))
    if unknown:
        raise ConfigError(f"unknown table(s) {', '.join(unknown)} (known: {', '.join(TABLES)})")
    env_table = data.get("env", {})
    if not isinstance(env_table, dict):
        raise ConfigError("[env] must be a table")
    if "world" in data:
        if "world" in env_table:
            raise ConfigError("give the world either as [world] or as [env.world], not both")
        if not isinstance(data["world"], dict):
            raise ConfigError("[world] must be a table")
        from_dict(WorldConfig, data["world"], where="world")  # errors name [world], as written
        env_table = {**env_table, "world": data["world"]}
    env = from_dict(EnvConfig, env_table, where="env")
    tables: dict[str, Any] = {}
    for name, cls in (("ppo", PPOConfig), ("network", NetworkConfig), ("train", TrainSettings)):
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{name}] must be a table")
        tables[name] = from_dict(cls, table, where=name)
    return TrainConfig(env=env, **tables)


def load_train_config(path: str | Path | None) -> TrainConfig:
    """TrainConfig from a TOML file, or the defaults when `path` is None."""
    return TrainConfig() if path is None else train_config_from_dict(load_toml(path))


def with_overrides(config: TrainConfig, **overrides: Any) -> TrainConfig:
    """Apply CLI overrides (None = keep). Keys: gamma lr clip depth hidden num_envs seed episodes
    env_steps threads."""
    ppo = replace(
        config.ppo,
        {"gamma": overrides.get("gamma"), "lr": overrides.get("lr"), "clip_coef": overrides.get("clip")},
        where="ppo",
    )
    net = replace(
        config.network, {"depth": overrides.get("depth"), "hidden": overrides.get("hidden")}, where="network"
    )
    tr = replace(
        config.train,
        {
            "num_envs": overrides.get("num_envs"),
            "seed": overrides.get("seed"),
            "episodes": overrides.get("episodes"),
            "torch_threads": overrides.get("threads"),
        },
        where="train",
    )
    if overrides.get("env_steps") is not None:
        tr = dataclasses.replace(tr, env_steps=int(overrides["env_steps"]))
    elif overrides.get("episodes") is not None:
        tr = dataclasses.replace(tr, env_steps=None)
    # TrainConfig checks the rules that span its tables when it is built.
    return dataclasses.replace(config, ppo=ppo, network=net, train=tr)


def check_seed(seed: int, name: str = "--seed") -> int:
    """`seed` if it is a non-negative integer (numpy and torch refuse negative seeds)."""
    if seed < 0:
        raise ConfigError(f"{name} must be >= 0, got {seed}")
    return seed


def new_run_dir(out: Path | None, root: Path = Path("runs")) -> Path:
    """`out`, or a fresh timestamped folder under `root`; an existing non-empty folder is refused."""
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = root / f"train-{stamp}"
        i = 1
        while out.exists():
            i += 1
            out = root / f"train-{stamp}-{i}"
    check_run_dir(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TrainError(f"cannot create run folder {out}: {e.strerror}") from None
    return out


def check_run_dir(out: Path) -> None:
    """Refuse `out` as a new run folder if it is a file, a non-empty folder, or under a file."""
    if out.exists() and not out.is_dir():
        raise TrainError(f"run folder {out} exists and is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        raise TrainError(f"run folder {out} exists and is not empty (use --resume {out} to continue it)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise TrainError(f"cannot create run folder {out}: {parent} is a file")
            break


def read_run_config(run_dir: Path) -> TrainConfig:
    p = run_dir / "config.json"
    if not p.is_file():
        raise TrainError(f"{run_dir} is not a training run folder (config.json missing)")
    try:
        return train_config_from_dict(json.loads(p.read_text()))
    except json.JSONDecodeError as e:
        raise TrainError(f"{p} is not valid JSON: {e}") from None


def run_training(
    config: TrainConfig,
    run_dir: Path,
    *,
    resume: bool = False,
    on_progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train in `run_dir` (fresh or resumed); writes the policy folder and summary.json when done."""
    from lfscan_cli.env import BatchedScanEnv

    if resume and not (run_dir / CHECKPOINT_NAME).is_file():
        raise TrainError(f"{run_dir} has no {CHECKPOINT_NAME} to resume from")
    atomic_write_json(run_dir / "config.json", config_to_dict(config))
    envs = BatchedScanEnv(config.env, config.train.num_envs, config.train.seed)
    result = train(
        config, envs, run_dir=run_dir, resume=resume, on_progress=on_progress, should_stop=should_stop
    )
    if not result.interrupted:
        save_policy(
            run_dir / "policy",
            result.model,
            config.env,
            config.network,
            trained={
                "episodes": result.episodes,
                "env_steps": result.env_steps,
                "wall_s": round(result.wall_s, 1),
                "seed": config.train.seed,
                "ppo": to_dict(config.ppo),
                "final_reward_mean": result.final_reward_mean,
                "final_coverage_mean": result.final_coverage_mean,
            },
        )
        atomic_write_json(run_dir / "summary.json", summary(result))
    return result


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """The TrainConfig as the TOML-shaped tables ([world] separate from [env])."""
    d = to_dict(config)
    env = d.pop("env")
    world = env.pop("world", None)
    out: dict[str, Any] = {}
    if world is not None:
        out["world"] = world
    out["env"] = env
    out.update(d)
    return out


def summary(result: TrainResult) -> dict[str, Any]:
    return {
        "run_dir": str(result.run_dir) if result.run_dir is not None else None,
        "episodes": result.episodes,
        "env_steps": result.env_steps,
        "updates": result.updates,
        "wall_s": round(result.wall_s, 3),
        "env_steps_per_s": round(result.env_steps_per_s, 1),
        "final_reward_mean": result.final_reward_mean,
        "final_coverage_mean": result.final_coverage_mean,
        "interrupted": result.interrupted,
        "policy_dir": str(result.run_dir / "policy") if result.run_dir and not result.interrupted else None,
    }
