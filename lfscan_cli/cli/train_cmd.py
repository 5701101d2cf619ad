"""`lfscan train`: PPO in the internal voxel environment -> a run folder."""

from __future__ import annotations

import signal
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, info, print_json, print_kv, progress
from lfscan_cli.cli.signals import on_signals
from lfscan_cli.errors import ConfigError


class Preset(StrEnum):
    """The recipes of lfscan_cli/rl/presets.py."""

    fast = "fast"
    paper = "paper"


def train(
    config: Annotated[
        Path | None, typer.Option("--config", "-c", help="TOML with [world] [env] [ppo] [network] [train].")
    ] = None,
    preset: Annotated[
        Preset | None,
        typer.Option(
            help="Base recipe: fast = the shipped policy's (lr 1e-3 annealed, 1024 worlds; the default "
            "without --config), paper = the paper's hyperparameters (lr 1e-4; the base of a --config "
            "file unless --preset is given).",
            show_default=False,
        ),
    ] = None,
    episodes: Annotated[int | None, typer.Option(help="Budget in finished episodes (default 3000).")] = None,
    env_steps: Annotated[int | None, typer.Option(help="Budget in env steps (instead of episodes).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of init, sampling and training worlds.")] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Run folder (default runs/train-<time>).")
    ] = None,
    resume: Annotated[Path | None, typer.Option(help="Continue the run in this folder exactly.")] = None,
    gamma: Annotated[float | None, typer.Option(help="Discount factor (default 0.9).")] = None,
    lr: Annotated[
        float | None, typer.Option(help="Learning rate (fast: 1e-3 decayed to 0; paper: 1e-4).")
    ] = None,
    clip: Annotated[float | None, typer.Option(help="PPO clip range (default 0.2).")] = None,
    depth: Annotated[
        int | None, typer.Option(help="Hidden layers after the map encoder (default 2).")
    ] = None,
    num_envs: Annotated[int | None, typer.Option(help="Environments stepped together.")] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads (default 1).")] = None,
    json_out: JsonOpt = False,
) -> None:
    """Train the leader's coverage policy with PPO.

    Writes RUN/config.json, RUN/metrics.csv (one row per episode), RUN/updates.csv and RUN/tb/
    (PPO health per update: losses, approx_kl, clipfrac, explained variance, learning rate;
    view with tensorboard --logdir RUN), RUN/checkpoint.safetensors and RUN/policy/ for lfscan
    eval and lfscan fly (both written after the first update and then every minute). The budget
    (--episodes or --env-steps) is checked after every env step. Ctrl-C writes a checkpoint and
    exits with 130; --resume RUN continues exactly where it stopped (a larger --episodes or
    --env-steps extends the budget).

    \b
    Examples:
      lfscan train --env-steps 1000000 --out runs/default
      lfscan train --preset paper --episodes 3000 --out runs/paper
      lfscan train --config examples/train.toml --episodes 200 --lr 5e-4 --json
      lfscan train --resume runs/default
    """
    from lfscan_cli.rl import run as runs

    if episodes is not None and env_steps is not None:
        raise ConfigError("give either --episodes or --env-steps, not both")
    if resume is not None:
        others = dict(
            config=config,
            preset=preset,
            seed=seed,
            out=out,
            gamma=gamma,
            lr=lr,
            clip=clip,
            depth=depth,
            num_envs=num_envs,
        )
        given = [k.replace("_", "-") for k, v in others.items() if v is not None]
        if given:
            raise ConfigError(f"--resume continues a run as configured; drop --{', --'.join(given)}")
        run_dir = resume
        cfg = runs.with_overrides(
            runs.read_run_config(run_dir), episodes=episodes, env_steps=env_steps, threads=threads
        )
    else:
        cfg = runs.with_overrides(
            runs.load_train_config(config, _preset_name(preset, config)),
            episodes=episodes,
            env_steps=env_steps,
            seed=seed,
            gamma=gamma,
            lr=lr,
            clip=clip,
            depth=depth,
            num_envs=num_envs,
            threads=threads,
        )
        run_dir = runs.new_run_dir(out)

    stop = {"requested": False}

    def on_sigint(signum: int) -> None:  # noqa: ARG001
        if stop["requested"]:
            raise KeyboardInterrupt
        stop["requested"] = True

    ts = cfg.train
    total = ts.env_steps if ts.env_steps is not None else ts.episodes
    unit = "steps" if ts.env_steps is not None else "episodes"
    with on_signals(on_sigint, (signal.SIGINT,)):
        with progress("train", total, unit) as update:

            def on_progress(p) -> None:
                done = p.env_steps if ts.env_steps is not None else p.episodes
                update(done, status=runs.progress_status(p))

            result = runs.run_training(
                cfg,
                run_dir,
                resume=resume is not None,
                on_progress=on_progress,
                should_stop=lambda: stop["requested"],
            )
    summary = runs.summary(result)
    if result.interrupted:
        info(runs.interrupted_message(result, run_dir))
        if json_out:
            print_json(summary)
        raise typer.Exit(130)
    if json_out:
        print_json(summary)
    else:
        print_kv(f"Training run {run_dir}", list(summary.items()))


def _preset_name(preset: Preset | None, config: Path | None) -> str | None:
    """The preset to start from: the one given, else fast without --config (the file's own base)."""
    if preset is not None:
        return preset.value
    return None if config is not None else Preset.fast.value


def register(app: typer.Typer) -> None:
    app.command("train")(train)
