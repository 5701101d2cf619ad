"""`lfscan eval`: a policy or a baseline over N seeded held-out episodes -> coverage table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, fmt_mean_ci, print_json, print_table, progress
from lfscan_cli.errors import ConfigError

ROWS = (
    ("coverage", "coverage_mean", "coverage_ci95"),
    ("reward", "reward_mean", "reward_ci95"),
    ("steps", "steps_mean", "steps_ci95"),
    ("collisions", "collisions_mean", "collisions_ci95"),
    ("boundary hits", "boundary_hits_mean", "boundary_hits_ci95"),
    ("depleted rate", "depleted_rate", "depleted_ci95"),
    ("returned-home rate", "returned_rate", "returned_ci95"),
)


def eval_(
    policy_dir: Annotated[
        Path | None, typer.Argument(help="Policy folder (policy.json + policy.safetensors).")
    ] = None,
    baseline: Annotated[
        str | None,
        typer.Option(metavar="<random|lawnmower|greedy>", help="Evaluate a baseline instead of a policy."),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", "-c", help="Env config TOML for a baseline (default: built-in)."),
    ] = None,
    episodes: Annotated[int, typer.Option(help="Held-out episodes.")] = 100,
    seed: Annotated[int, typer.Option(help="Evaluation seed (worlds never used in training).")] = 0,
    world: Annotated[Path | None, typer.Option(help="Fly every episode on this world .npz.")] = None,
    sorties: Annotated[
        int | None,
        typer.Option(help="Campaign: this many sorties per held-out world, the map carried over."),
    ] = None,
    pairs: Annotated[
        int | None,
        typer.Option(help="Leader-follower pairs flying each world together (default: env.pairs, 1)."),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Evaluate a policy or a baseline on held-out worlds.

    Evaluation worlds come from the env seeded with 1e9 + SEED; training seeds stay below 1e9, so
    evaluation never sees a training world. Every policy evaluated with the same --episodes and
    --seed flies the same worlds, so tables are comparable. A baseline uses the env config of
    --config, or the defaults.

    \b
    Examples:
      lfscan eval policies/default --episodes 100
      lfscan eval --baseline lawnmower --episodes 100 --json
      lfscan eval runs/default/policy --world examples/world.npz
      lfscan eval policies/default --sorties 3 --episodes 20 --json
      lfscan eval --baseline greedy --sorties 2 --pairs 2 --episodes 20

    With --sorties or --pairs, --episodes is the number of held-out worlds: each is flown SORTIES
    times (fresh batteries, the same launch, the measured map carried over) by PAIRS pairs.
    """
    from lfscan_cli.rl.evaluate import check_eval_args, evaluate
    from lfscan_cli.rl.policy import load_policy, make_baseline
    from lfscan_cli.rl.run import load_train_config

    if (policy_dir is None) == (baseline is None):
        raise ConfigError("give a POLICY_DIR or --baseline NAME (one of them)")
    check_eval_args(episodes, seed)
    if policy_dir is not None:
        if config is not None:
            raise ConfigError("--config is for baselines; a policy folder carries its own env config")
        pol = load_policy(policy_dir)
        env_config = pol.env_config
    else:
        env_config = load_train_config(config).env
        pol = make_baseline(str(baseline), env_config, seed)
    if pairs is None:
        pairs = int(env_config.pairs)
    if sorties is not None or pairs != 1:
        if world is not None:
            raise ConfigError(
                "--world cannot be combined with --sorties/--pairs (campaigns fly held-out worlds)"
            )
        _campaign(pol, env_config, 1 if sorties is None else sorties, pairs, episodes, seed, json_out)
        return
    w = None
    if world is not None:
        from lfscan_cli.world import load_world

        w = load_world(world)
    with progress(f"eval {pol.name}", episodes, "episodes") as update:
        result = evaluate(pol, env_config, episodes=episodes, seed=seed, world=w, on_progress=update)
    s = result.summary()
    if json_out:
        print_json(s)
        return
    rows = []
    for label, mk, ck in ROWS:
        rows.append((label, *fmt_mean_ci(s[mk], *s[ck])))
    where = f"on {world}" if world is not None else "held-out"
    print_table(f"{pol.name}: {episodes} {where} episodes (seed {seed})", ["metric", "mean", "95% CI"], rows)


def _campaign(pol, env_config, sorties: int, pairs: int, worlds: int, seed: int, json_out: bool) -> None:
    from lfscan_cli.rl.campaign import check_campaign_args, evaluate_campaign

    check_campaign_args(sorties, pairs)
    with progress(f"campaign {pol.name}", sorties, "sorties") as update:
        result = evaluate_campaign(
            pol, env_config, sorties=sorties, worlds=worlds, seed=seed, pairs=pairs, on_progress=update
        )
    s = result.summary()
    if json_out:
        print_json(s)
        return
    rows = [
        (f"coverage after sortie {r['sortie']}", *fmt_mean_ci(r["mean"], *r["ci95"]))
        for r in s["coverage_by_sortie"]
    ]
    for label, table, digits in (
        ("sorties to", "sorties_to", 2),
        ("mission steps to", "mission_steps_to", 0),
    ):
        for key, v in s[table].items():
            rows.append((f"{label} {key} ({v['reached']}/{v['of']} worlds)", *_reach_cells(v, digits)))
    title = f"{pol.name}: {sorties} sorties x {pairs} pair(s) on {worlds} held-out worlds (seed {seed})"
    print_table(title, ["metric", "mean", "95% CI / median"], rows)


def _reach_cells(v: dict, digits: int) -> tuple[str, str]:
    """Mean (with its interval) when every world got there; else '>= lower bound' (unreached worlds
    counted as one past the campaign), so a policy is never flattered by its unreached worlds."""
    med = "" if v["median"] is None else f"median {v['median']:g}"
    if v["mean"] is not None:
        lo, hi = v["ci95"]
        ci = "" if lo != lo else f"[{lo:.{digits}f}, {hi:.{digits}f}]"  # NaN with one world
        return f"{v['mean']:.{digits}f}", " ".join(x for x in (ci, med) if x) or "-"
    return f">= {v['mean_lower_bound']:.{digits}f}", med or "-"


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_)
