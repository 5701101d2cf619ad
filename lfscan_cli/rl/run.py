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
from lfscan_cli.errors import ConfigError, TrainError
from lfscan_cli.rl.checkpoint import CHECKPOINT_NAME
from lfscan_cli.rl.evaluate import EVAL_WORLD_SEED
from lfscan_cli.rl.policy import save_policy
from lfscan_cli.rl.ppo import Progress, TrainConfig, TrainResult, train

TABLES = ("world", "env", "ppo", "network", "train")


def train_config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """TrainConfig from the tables [world], [env], [ppo], [network], [train] (all optional)."""
    unknown = sorted(set(data) - set(TABLES))
    if unknown:
        raise ConfigError(f"unknown table(s) {', '.join(unknown)} (known: {', '.join(TABLES)})")
    env = dict(data.get("env", {}))
    if "world" in data:
        if "world" in env:
            raise ConfigError("give the world either as [world] or as [env.world], not both")
        env["world"] = data["world"]
    return from_dict(
        TrainConfig,
        {"env": env, **{k: data[k] for k in ("ppo", "network", "train") if k in data}},
        where="config",
    )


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
    out = dataclasses.replace(config, ppo=ppo, network=net, train=tr)
    validate(out)
    return out


def validate(config: TrainConfig) -> None:
    ts = config.train
    if ts.seed < 0:
        raise ConfigError("train.seed must be >= 0")
    if config.env.world_seed + config.env.world_pool_size > EVAL_WORLD_SEED:
        raise ConfigError(
            f"env.world_seed + env.world_pool_size must stay below {EVAL_WORLD_SEED} (evaluation worlds start there)"
        )
    if ts.num_envs < 1:
        raise ConfigError("train.num_envs must be at least 1")
    if ts.episodes < 1 and ts.env_steps is None:
        raise ConfigError("train.episodes must be at least 1")
    if ts.env_steps is not None and ts.env_steps < 1:
        raise ConfigError("train.env_steps must be at least 1")
    if not 0.0 <= config.ppo.gamma <= 1.0:
        raise ConfigError("ppo.gamma must be in [0, 1]")
    if config.ppo.lr <= 0:
        raise ConfigError("ppo.lr must be > 0")


def new_run_dir(out: Path | None, root: Path = Path("runs")) -> Path:
    """`out`, or a fresh timestamped folder under `root`; an existing non-empty folder is refused."""
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = root / f"train-{stamp}"
        i = 1
        while out.exists():
            i += 1
            out = root / f"train-{stamp}-{i}"
    if out.exists() and any(out.iterdir()):
        raise TrainError(f"run folder {out} exists and is not empty (use --resume {out} to continue it)")
    out.mkdir(parents=True, exist_ok=True)
    return out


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
