"""The paper's hyperparameter sweep: train every grid point for a budget, evaluate it, rank by reward.

Backends: `local` runs the grid points in a process pool on this machine; `ray` hands them to Ray
Tune (a local Ray started for the sweep, or an existing cluster via `address`). Each grid point
trains with the same seed and is evaluated on the same held-out worlds, so rows differ only by
their hyperparameters.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from lfscan_cli.config import check, setting
from lfscan_cli.errors import ConfigError

PAPER_GRID = {"gamma": (0.9, 0.95, 0.99), "lr": (1e-4, 5e-4, 1e-3), "depth": (2, 3, 4)}


@dataclass
class SweepConfig:
    """A grid, its budget and where it runs."""

    TABLE: ClassVar[str] = "sweep"

    gammas: Sequence[float] = setting(PAPER_GRID["gamma"], gt=0.0, le=1.0)
    """Discount factors to try."""
    lrs: Sequence[float] = setting(PAPER_GRID["lr"], gt=0.0, le=1.0)
    """Learning rates to try."""
    depths: Sequence[int] = setting(PAPER_GRID["depth"], ge=1, le=16)
    """Network depths (hidden layers after the encoder) to try."""
    budget_episodes: int = setting(3000, ge=1, le=10**9)
    """Training budget per grid point, episodes (the paper's 3000)."""
    budget_env_steps: int | None = setting(None, ge=1, le=10**13)
    """Training budget per grid point in env steps (replaces budget_episodes when set)."""
    eval_episodes: int = setting(100, ge=1, le=1_000_000)
    """Held-out evaluation episodes per grid point."""
    seed: int = setting(0, ge=0, le=2**62)
    """Training seed (the same for every grid point) and evaluation seed."""
    backend: Literal["local", "ray"] = "local"
    """Where the grid points run."""
    workers: int = setting(2, ge=1, le=1024)
    """Grid points trained at once (process-pool size, or CPUs of a local Ray)."""
    address: str | None = None
    """Ray cluster to join (e.g. ray://head:10001 or auto); None starts a local Ray."""
    base: dict[str, Any] = field(default_factory=dict)
    """The train config tables every grid point starts from (as from a TOML file)."""

    def __post_init__(self) -> None:
        check(self)

    def points(self) -> list[dict[str, Any]]:
        return [
            {"gamma": float(g), "lr": float(lr), "depth": int(d)}
            for g, lr, d in itertools.product(self.gammas, self.lrs, self.depths)
        ]


def run_point(
    base: dict[str, Any],
    point: dict[str, Any],
    budget_episodes: int,
    eval_episodes: int,
    seed: int,
    budget_env_steps: int | None = None,
) -> dict[str, Any]:
    """Train one grid point (no run folder) and evaluate it; returns one result row."""
    from lfscan_cli.env import BatchedScanEnv
    from lfscan_cli.rl.evaluate import evaluate
    from lfscan_cli.rl.policy import LearnedPolicy
    from lfscan_cli.rl.ppo import train
    from lfscan_cli.rl.run import train_config_from_dict, with_overrides

    budget = {"env_steps": budget_env_steps} if budget_env_steps else {"episodes": budget_episodes}
    cfg = with_overrides(train_config_from_dict(base), seed=seed, **budget, **point)
    t0 = time.perf_counter()
    envs = BatchedScanEnv(cfg.env, cfg.train.num_envs, cfg.train.seed)
    result = train(cfg, envs)
    train_s = time.perf_counter() - t0
    pol = LearnedPolicy(result.model, cfg.env, cfg.network)
    s = evaluate(pol, cfg.env, episodes=eval_episodes, seed=seed).summary()
    return {
        **point,
        "train_episodes": result.episodes,
        "train_env_steps": result.env_steps,
        "train_s": round(train_s, 2),
        "eval_episodes": eval_episodes,
        "reward_mean": s["reward_mean"],
        "reward_ci95": s["reward_ci95"],
        "coverage_mean": s["coverage_mean"],
        "coverage_ci95": s["coverage_ci95"],
        "returned_rate": s["returned_rate"],
    }


def run_sweep(
    config: SweepConfig, on_result: Callable[[dict[str, Any]], None] | None = None
) -> list[dict[str, Any]]:
    """All grid points, sorted by mean evaluation reward (best first, marked `best`)."""
    pts = validate_sweep(config)
    if config.backend == "local":
        rows = _run_local(config, pts, on_result)
    elif config.backend == "ray":
        rows = _run_ray(config, pts, on_result)
    else:
        raise ConfigError(f"unknown sweep backend {config.backend!r} (local or ray)")
    rows.sort(key=lambda r: r["reward_mean"], reverse=True)
    for i, r in enumerate(rows):
        r["rank"] = i + 1
        r["best"] = i == 0
    return rows


def validate_sweep(config: SweepConfig) -> list[dict[str, Any]]:
    """The grid points, after checking the budget, seed, backend options and every point's config.

    Every point's full train config is built and validated here, so a bad grid value fails in
    milliseconds rather than after the points before it have trained.
    """
    from lfscan_cli.rl.evaluate import check_eval_args
    from lfscan_cli.rl.run import train_config_from_dict, with_overrides

    pts = config.points()
    if not pts:
        raise ConfigError("the sweep grid is empty")
    check_eval_args(config.eval_episodes, config.seed)
    if config.backend == "ray" and config.address is not None:
        ray_address_endpoint(config.address)
    base = train_config_from_dict(config.base)
    budget = (
        {"env_steps": config.budget_env_steps}
        if config.budget_env_steps
        else {"episodes": config.budget_episodes}
    )
    for p in pts:
        try:
            with_overrides(base, seed=config.seed, **budget, **p)
        except ConfigError as e:
            raise ConfigError(
                f"grid point gamma={p['gamma']} lr={p['lr']:g} depth={p['depth']}: {e}"
            ) from None
    return pts


def ray_address_endpoint(address: str) -> tuple[str, int] | None:
    """(host, port) of a Ray `--address` (HOST:PORT or ray://HOST:PORT); None for auto/local.

    Raises ConfigError for any other form.
    """
    if address in ("auto", "local"):
        return None
    rest = address.removeprefix("ray://")
    host, sep, port_text = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ConfigError(f"--address must be auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    return host, int(port_text)


RAY_CONNECT_TIMEOUT_S = 3.0
"""How long a TCP probe of a Ray head may take before the cluster counts as unreachable."""


def _probe_ray_head(address: str) -> None:
    # Ray retries an unreachable head for minutes and logs every attempt; a plain TCP connect with
    # a timeout tells "nothing listens there" in seconds.
    import socket

    endpoint = ray_address_endpoint(address)
    if endpoint is None:
        return
    try:
        with socket.create_connection(endpoint, timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        why = e.strerror or str(e) or type(e).__name__
        raise ConfigError(f"cannot reach the Ray cluster at {address}: {why}") from None


def _run_local(config: SweepConfig, pts: list[dict[str, Any]], on_result) -> list[dict[str, Any]]:
    import multiprocessing as mp

    args = (config.budget_episodes, config.eval_episodes, config.seed, config.budget_env_steps)
    rows: list[dict[str, Any]] = []
    if config.workers <= 1:
        for p in pts:
            rows.append(run_point(config.base, p, *args))
            if on_result:
                on_result(rows[-1])
        return rows
    # spawn: a forked child would inherit torch's thread pool state from the parent.
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=config.workers, mp_context=ctx) as pool:
        futs = [pool.submit(run_point, config.base, p, *args) for p in pts]
        for f in as_completed(futs):
            rows.append(f.result())
            if on_result:
                on_result(rows[-1])
    return rows


def _run_ray(config: SweepConfig, pts: list[dict[str, Any]], on_result) -> list[dict[str, Any]]:
    if config.address:
        _probe_ray_head(config.address)  # before importing Ray, which alone takes seconds
    try:
        import ray
        from ray import tune
    except ImportError:
        raise ConfigError(
            "the ray backend needs Ray Tune, an optional extra: pip install 'lfscan_cli[ray]' "
            "(or pip install 'ray[tune]')"
        ) from None

    base, budget, n_eval, seed = config.base, config.budget_episodes, config.eval_episodes, config.seed
    budget_steps = config.budget_env_steps

    def trainable(params: dict[str, Any]) -> dict[str, Any]:
        row = run_point(base, dict(params), budget, n_eval, seed, budget_steps)
        # Tune wants scalar metrics; the intervals travel as their ends.
        return {
            **{k: v for k, v in row.items() if not isinstance(v, list)},
            "reward_ci95_lo": row["reward_ci95"][0],
            "reward_ci95_hi": row["reward_ci95"][1],
            "coverage_ci95_lo": row["coverage_ci95"][0],
            "coverage_ci95_hi": row["coverage_ci95"][1],
        }

    started = False
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
        quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
        try:
            # Ray's own messages must not reach stdout (the table or the --json document lives there).
            with contextlib.redirect_stdout(sys.stderr):
                if config.address:
                    os.environ.setdefault(
                        "RAY_gcs_rpc_server_connect_timeout_s", str(int(RAY_CONNECT_TIMEOUT_S))
                    )
                    ray.init(address=config.address, **quiet)
                else:
                    ray.init(num_cpus=max(1, config.workers), include_dashboard=False, **quiet)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
            where = f"the Ray cluster at {config.address}" if config.address else "a local Ray"
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(f"cannot start or join {where}: {first}") from None
        started = True
    try:
        space = {
            "gamma": tune.grid_search(sorted({p["gamma"] for p in pts})),
            "lr": tune.grid_search(sorted({p["lr"] for p in pts})),
            "depth": tune.grid_search(sorted({p["depth"] for p in pts})),
        }
        storage = tempfile.mkdtemp(prefix="lfscan-sweep-")
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space=space,
            tune_config=tune.TuneConfig(metric="reward_mean", mode="max"),
            run_config=tune.RunConfig(storage_path=storage, name="sweep", verbose=0),
        )
        # Tune reports progress on stdout; keep stdout for our table / JSON document.
        with contextlib.redirect_stdout(sys.stderr):
            grid = tuner.fit()
        rows = []
        for res in grid:
            if res.error is not None:
                raise ConfigError(f"a sweep trial failed: {str(res.error).splitlines()[0]}")
            m = res.metrics
            keys = ("gamma", "lr", "depth", "train_episodes", "train_env_steps", "train_s", "eval_episodes")
            row = {k: m[k] for k in keys}
            row.update(
                reward_mean=m["reward_mean"],
                reward_ci95=[m["reward_ci95_lo"], m["reward_ci95_hi"]],
                coverage_mean=m["coverage_mean"],
                coverage_ci95=[m["coverage_ci95_lo"], m["coverage_ci95_hi"]],
                returned_rate=m["returned_rate"],
            )
            rows.append(row)
            if on_result:
                on_result(row)
        return rows
    finally:
        if started:
            ray.shutdown()
