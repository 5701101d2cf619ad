"""Training runs on disk: config from TOML + overrides, the run folder, resume, the final policy.

A run folder holds `config.json` (the full TrainConfig it ran with), `metrics.csv` (one row per
finished episode), `updates.csv` (one row per PPO update: losses, KL, clip fraction, ...), `tb/`
(the same as TensorBoard event files), `checkpoint.safetensors` (latest checkpoint, written
atomically) with `policy/` beside it (a policy folder for `lfscan eval` and `lfscan fly`, rewritten
with every checkpoint) and, when the budget is spent, `summary.json`.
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
from lfscan_cli.errors import ConfigError, EnvError, TrainError
from lfscan_cli.rl.checkpoint import CHECKPOINT_NAME
from lfscan_cli.rl.network import NetworkConfig
from lfscan_cli.rl.policy import save_policy
from lfscan_cli.rl.ppo import PPOConfig, Progress, TrainConfig, TrainResult, TrainSettings, train

TABLES = ("world", "env", "ppo", "network", "train", "gas")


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
    if "gas" in data:  # [gas]: the env carries a plume (lfscan_cli/gas/envplume.py)
        env_table = {**env_table, "gas": data["gas"]}
    env = from_dict(EnvConfig, env_table, where="env")
    tables: dict[str, Any] = {}
    for name, cls in (("ppo", PPOConfig), ("network", NetworkConfig), ("train", TrainSettings)):
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{name}] must be a table")
        tables[name] = from_dict(cls, table, where=name)
    return TrainConfig(env=env, **tables)


def load_train_config(path: str | Path | None, preset: str | None = None) -> TrainConfig:
    """TrainConfig from a TOML file over a preset's tables (`rl/presets.py`; None = the defaults)."""
    from lfscan_cli.rl.presets import merge_tables, preset_tables

    base = preset_tables(preset) if preset is not None else {}
    if path is None:
        return train_config_from_dict(base)
    return train_config_from_dict(merge_tables(base, load_toml(path)))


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
        if (out / "config.json").is_file():
            raise TrainError(f"run folder {out} already holds a run (continue it with --resume {out})")
        raise TrainError(f"run folder {out} exists and is not empty (give --out a new or empty folder)")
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
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainError(f"{p} is not valid JSON: {e}") from None
    except RecursionError:
        raise TrainError(f"{p} nests too deeply to be a run config") from None
    except OSError as e:
        raise TrainError(f"cannot read {p}: {e.strerror}") from None
    if not isinstance(data, dict):
        raise TrainError(f"{p} must hold a JSON object of config tables")
    return train_config_from_dict(data)


def run_training(
    config: TrainConfig,
    run_dir: Path,
    *,
    resume: bool = False,
    on_progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """Train in `run_dir` (fresh or resumed); every checkpoint also writes `run_dir/policy/`.

    So an interrupted run can be evaluated and flown as it stands (its policy.json says how far it
    got: `trained.complete`). A run folder stopped before its first checkpoint holds nothing to
    continue; resuming it starts it again from the beginning with its config. summary.json is
    written when the budget is spent.
    """
    from lfscan_cli.rl.ppo import budget_done, make_envs

    if resume and not (run_dir / CHECKPOINT_NAME).is_file():
        resume = False  # stopped before its first checkpoint: nothing to continue, start again
    try:
        atomic_write_json(run_dir / "config.json", config_to_dict(config))
    except OSError as e:
        raise TrainError(f"cannot write to the run folder {run_dir}: {e.strerror or e}") from None
    try:
        envs = make_envs(config)
    except EnvError as e:
        raise TrainError(f"cannot build the training envs: {e}") from None

    shield = config.train.policy_return_shield_steps
    policy_network = (
        config.network if shield is None else dataclasses.replace(config.network, return_shield_steps=shield)
    )

    # The policy flies sorties one at a time (lfscan eval --sorties, lfscan fly --continue carry the
    # map); the campaign length is how it was trained, recorded under `trained`.
    policy_env = dataclasses.replace(config.env, campaign_sorties=1)

    def write_policy(model, counters: dict[str, Any]) -> None:
        save_policy(
            run_dir / "policy",
            model,
            policy_env,
            policy_network,
            trained={
                "complete": budget_done(config.train, counters["episodes"], counters["env_steps"]),
                "episodes": counters["episodes"],
                "env_steps": counters["env_steps"],
                "updates": counters["updates"],
                "wall_s": round(counters["wall_s"], 1),
                "seed": config.train.seed,
                "campaign_sorties": config.env.campaign_sorties,
                "init_policy": config.train.init_policy,
                "ppo": to_dict(config.ppo),
                "final_reward_mean": _mean_or_none(counters["recent_reward"]),
                "final_coverage_mean": _mean_or_none(counters["recent_coverage"]),
            },
        )

    result = train(
        config,
        envs,
        run_dir=run_dir,
        resume=resume,
        on_progress=on_progress,
        should_stop=should_stop,
        on_checkpoint=write_policy,
    )
    if not result.interrupted:
        try:
            atomic_write_json(run_dir / "summary.json", summary(result))
        except OSError as e:
            raise TrainError(f"cannot write to the run folder {run_dir}: {e.strerror or e}") from None
    return result


def _mean_or_none(xs: list[float]) -> float | None:
    return float(sum(xs) / len(xs)) if xs else None


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """The TrainConfig as the TOML-shaped tables ([world] separate from [env])."""
    d = to_dict(config)
    env = d.pop("env")
    world = env.pop("world", None)
    gas = env.pop("gas", None)
    out: dict[str, Any] = {}
    if world is not None:
        out["world"] = world
    out["env"] = env
    if gas is not None:
        out["gas"] = gas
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
        "policy_dir": str(result.run_dir / "policy") if result.run_dir and result.updates else None,
    }


def progress_status(p: Progress) -> str:
    """The training bar's status (at most 24 characters, so the bar fits 80 columns): the 100-episode
    means of coverage and reward, and env steps/s."""
    return f"cov {p.coverage_mean:.3f} r {p.reward_mean:.0f} {_short_count(p.env_steps_per_s)}/s"[:24]


def _short_count(x: float) -> str:
    if x >= 1e6:
        return f"{x / 1e6:.1f}M"
    if x >= 1e4:
        return f"{x / 1e3:.0f}k"
    return f"{x:,.0f}"


def interrupted_message(result: TrainResult, run_dir: Path) -> str:
    """What a Ctrl-C'd run left behind and the two commands that carry on from it."""
    if not result.updates:
        return (
            f"interrupted before the first update: nothing trained yet; start it again with: "
            f"lfscan train --resume {run_dir}"
        )
    return (
        f"interrupted after {result.episodes:,} episodes ({result.env_steps:,} env steps): checkpoint and "
        f"policy written; evaluate: lfscan eval {run_dir / 'policy'}; continue: lfscan train --resume {run_dir}"
    )
