"""`lfscan sweep`: the paper's hyperparameter grid, on local processes or Ray Tune."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, info, print_json, print_table, progress
from lfscan_cli.errors import ConfigError


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--{name} must be comma-separated numbers, got {text!r}") from None


def _check_csv_target(path: Path) -> None:
    # Checked before the grid trains: a sweep can take hours, its table must have somewhere to go.
    if path.is_dir():
        raise ConfigError(f"--csv {path} is a folder; give a file path such as {path / 'sweep.csv'}")
    # Missing folders are created when the CSV is written; the nearest existing one must allow it.
    parent = next(p for p in path.absolute().parents if p.exists())
    if not parent.is_dir():
        raise ConfigError(f"--csv {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--csv {path}: folder {parent} is not writable")


def sweep(
    backend: Annotated[
        str, typer.Option(metavar="<local|ray>", help="local (process pool) or ray (Ray Tune).")
    ] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster to join (ray backend), e.g. auto.")] = None,
    gammas: Annotated[str, typer.Option(help="Discount factors, comma-separated.")] = "0.9,0.95,0.99",
    lrs: Annotated[str, typer.Option(help="Learning rates, comma-separated.")] = "1e-4,5e-4,1e-3",
    depths: Annotated[str, typer.Option(help="Network depths, comma-separated.")] = "2,3,4",
    budget_episodes: Annotated[int, typer.Option(help="Training episodes per grid point.")] = 3000,
    budget_env_steps: Annotated[
        int | None, typer.Option(help="Training env steps per grid point (instead of episodes).")
    ] = None,
    eval_episodes: Annotated[int, typer.Option(help="Held-out evaluation episodes per grid point.")] = 100,
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Base train config TOML.")] = None,
    seed: Annotated[int, typer.Option(help="Training and evaluation seed.")] = 0,
    workers: Annotated[int, typer.Option(help="Grid points at once (processes or Ray CPUs).")] = 2,
    csv_out: Annotated[
        Path | None, typer.Option("--csv", help="Also write the table to this CSV file.")
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Train and evaluate every point of a hyperparameter grid; rank by mean evaluation reward.

    The default grid is the paper's: discount {0.9, 0.95, 0.99} x learning rate {1e-4, 5e-4, 1e-3}
    x depth {2, 3, 4} (27 points). The best configuration is marked with '*'.

    \b
    Examples:
      lfscan sweep --budget-episodes 3000 --eval-episodes 100 --csv sweep.csv
      lfscan sweep --budget-env-steps 200000 --workers 2 --config policies/default/train.toml
      lfscan sweep --gammas 0.9,0.99 --lrs 1e-4 --depths 2 --budget-episodes 50 --json
      lfscan sweep --backend ray --address auto
    """
    from lfscan_cli.config import ConfigFieldError, load_toml
    from lfscan_cli.rl.sweep import SweepConfig, run_sweep, validate_sweep

    if backend not in ("local", "ray"):
        raise ConfigError(f"--backend must be local or ray, got {backend!r}")
    try:
        depth_list = [int(x) for x in depths.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--depths must be comma-separated integers, got {depths!r}") from None
    try:
        cfg = SweepConfig(
            gammas=_floats(gammas, "gammas"),
            lrs=_floats(lrs, "lrs"),
            depths=depth_list,
            budget_episodes=budget_episodes,
            budget_env_steps=budget_env_steps,
            eval_episodes=eval_episodes,
            seed=seed,
            backend=backend,  # type: ignore[arg-type]
            workers=workers,
            address=address,
            base=load_toml(config) if config is not None else {},
        )
    except ConfigFieldError as e:
        if e.table != SweepConfig.TABLE:
            raise
        raise ConfigError(f"--{e.key.replace('_', '-')} {e.problem}") from None
    if csv_out is not None:
        _check_csv_target(csv_out)
    n = len(validate_sweep(cfg))
    with progress("sweep", n, "configs") as update:
        done = [0]

        def on_result(row) -> None:
            done[0] += 1
            update(done[0], status=f"gamma {row['gamma']} lr {row['lr']:g} depth {row['depth']}")

        rows = run_sweep(cfg, on_result=on_result)
    cols = [
        "rank",
        "best",
        "gamma",
        "lr",
        "depth",
        "reward_mean",
        "reward_ci95",
        "coverage_mean",
        "coverage_ci95",
        "returned_rate",
        "train_episodes",
        "train_env_steps",
        "train_s",
    ]
    if csv_out is not None:
        from lfscan_cli.atomic import atomic_write_text

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(cols)
        for r in rows:
            w.writerow([r[c] if not isinstance(r[c], list) else f"{r[c][0]:.6g};{r[c][1]:.6g}" for c in cols])
        atomic_write_text(csv_out, buf.getvalue())
        if not json_out:
            info(f"wrote {csv_out}")
    if json_out:
        print_json({"backend": backend, "points": n, "best": rows[0], "results": rows})
        return
    budget_text = (
        f"{budget_env_steps} training env steps"
        if budget_env_steps
        else f"{budget_episodes} training episodes"
    )
    table = []
    for r in rows:
        table.append(
            (
                f"{r['rank']}{' *' if r['best'] else ''}",
                r["gamma"],
                f"{r['lr']:g}",
                r["depth"],
                f"{r['reward_mean']:.2f} [{r['reward_ci95'][0]:.2f}, {r['reward_ci95'][1]:.2f}]",
                f"{r['coverage_mean']:.3f} [{r['coverage_ci95'][0]:.3f}, {r['coverage_ci95'][1]:.3f}]",
                r["returned_rate"],
                r["train_s"],
            )
        )
    print_table(
        f"Sweep ({backend}, {budget_text}, {eval_episodes} eval episodes each)",
        ["rank", "gamma", "lr", "depth", "reward (95% CI)", "coverage (95% CI)", "returned", "train s"],
        table,
    )


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep)
