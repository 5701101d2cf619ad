"""Env steps/s of BatchedScanEnv against gymnasium's SyncVectorEnv of single envs, same work, one run.

Actions are pre-sampled (uniform over the 8 movement/orbit actions, RETURN with probability 0.5%,
so episodes end and auto-reset at a realistic rate). Each figure is the median of several repeats.
Besides wall-clock steps/s it prints CPU-time steps/s (process time), which is what a core of its
own would give when other jobs share the machine.

`--mix moves` samples only the six translations (and RETURN): nearly every pair's window moves every
step, so the env's shortcut for pairs that stay in place (orbits, blocked moves) does not help; it is
the slower case, closer to a policy that mostly flies.

    .venv/bin/python benchmarks/env_throughput.py [--sizes 1,64,256,1024] [--steps 200] [--repeats 5]
        [--mix uniform|moves]

`--pairs K` (K > 1): pair-steps/s of SwarmScanEnv with N worlds x K pairs (one shared map per world,
separation checks) against the same work as K single-pair BatchedScanEnvs of N stepped in turn
(`--sizes` are then world counts; the repeats of the two alternate). The swarm counts only the
pair-steps that happened: a pair whose sortie ended idles until its world's other pairs end (the
"idle rows" column); the single envs reset each pair alone, so all their rows step.

    .venv/bin/python benchmarks/env_throughput.py --pairs 4 --sizes 256
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

from lfscan_cli.env import BatchedScanEnv, EnvConfig, LeaderFollowerScanEnv


def sample_actions(n: int, steps: int, seed: int, mix: str = "uniform") -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 8 if mix == "uniform" else 6, size=(steps, n))
    a[rng.random((steps, n)) < 0.005] = 8
    return a


def bench_batched(
    cfg: EnvConfig, n: int, steps: int, repeats: int, mix: str = "uniform"
) -> tuple[float, float]:
    env = BatchedScanEnv(cfg, num_envs=n, seed=0)
    env.reset()
    acts = sample_actions(n, steps, 1, mix)
    for a in acts[: min(20, steps)]:  # warm-up
        env.step(a)
    rates, cpu_rates = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for a in acts:
            env.step(a)
        rates.append(n * steps / (time.perf_counter() - t0))
        cpu_rates.append(n * steps / max(time.process_time() - c0, 1e-9))
        env.pop_episode_stats()
    return statistics.median(rates), statistics.median(cpu_rates)


def bench_sync(cfg: EnvConfig, n: int, steps: int, repeats: int, mix: str = "uniform") -> tuple[float, float]:
    venv = gym.vector.SyncVectorEnv(
        [lambda: LeaderFollowerScanEnv(cfg) for _ in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        copy=False,
    )
    venv.reset(seed=0)
    acts = sample_actions(n, steps, 1, mix)
    for a in acts[: min(5, steps)]:
        venv.step(a)
    rates, cpu_rates = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for a in acts:
            venv.step(a)
        rates.append(n * steps / (time.perf_counter() - t0))
        cpu_rates.append(n * steps / max(time.process_time() - c0, 1e-9))
    venv.close()
    return statistics.median(rates), statistics.median(cpu_rates)


def bench_pairs(
    cfg: EnvConfig, n: int, k: int, steps: int, repeats: int, mix: str, kernel: str = "auto"
) -> tuple[list, list, float]:
    """Median (wall, cpu) pair-steps/s of SwarmScanEnv(n worlds x k pairs) and of k BatchedScanEnv(n) in
    turn, and the fraction of the swarm's rows that were idle.

    The swarm counts only the pair-steps that happened (`acted`: a pair whose sortie ended waits,
    idle, until the other pairs of its world have ended too; its row is not a step). Every single
    env's pair steps every time (it resets alone).
    """
    from lfscan_cli.env.swarm import SwarmScanEnv

    swarm = SwarmScanEnv(cfg, n, k, seed=0, kernel=kernel)
    swarm.reset()
    singles = [BatchedScanEnv(cfg, num_envs=n, seed=1 + j) for j in range(k)]
    for e in singles:
        e.reset()
    acts = sample_actions(n * k, steps, 1, mix)
    split = [np.ascontiguousarray(acts[:, j::k]) for j in range(k)]  # each single env's actions
    for t in range(min(20, steps)):  # warm-up (and the kernels' compilation)
        swarm.step(acts[t])
        for j, e in enumerate(singles):
            e.step(split[j][t])
    out: dict[str, list[tuple[float, float]]] = {"swarm": [], "singles": []}
    idle = []
    for _ in range(repeats):
        acted = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for a in acts:
            swarm.step(a)
            acted += int(np.count_nonzero(swarm.acted))
        out["swarm"].append((acted / (time.perf_counter() - t0), acted / (time.process_time() - c0)))
        idle.append(1.0 - acted / (n * k * steps))
        swarm.pop_episode_stats()
        t0, c0 = time.perf_counter(), time.process_time()
        for t in range(steps):
            for j, e in enumerate(singles):
                e.step(split[j][t])
        out["singles"].append(
            (n * k * steps / (time.perf_counter() - t0), n * k * steps / (time.process_time() - c0))
        )
        for e in singles:
            e.pop_episode_stats()
    med = {key: [statistics.median(x[i] for x in v) for i in range(2)] for key, v in out.items()}
    return med["swarm"], med["singles"], statistics.median(idle)


def main_pairs(args: argparse.Namespace) -> None:
    cfg = EnvConfig()
    k = args.pairs
    print(
        f"config: world {cfg.world.shape}, window {cfg.window_vox}, {k} pairs per world, actions {args.mix}, "
        f"swarm kernel {args.kernel}"
    )
    print(f"load average before: {_load()}")
    print(
        f"{'worlds':>6} {'swarm pair-steps/s':>19} {'(cpu)':>11} {'idle rows':>9} "
        f"{'K singles in turn/s':>20} {'(cpu)':>11} {'ratio':>7} {'(cpu)':>7}"
    )
    for n in (int(x) for x in args.sizes.split(",")):
        (sw, swc), (si, sic), idle = bench_pairs(cfg, n, k, args.steps, args.repeats, args.mix, args.kernel)
        print(
            f"{n:>6} {sw:>19,.0f} {swc:>11,.0f} {idle:>9.1%} {si:>20,.0f} {sic:>11,.0f} "
            f"{sw / si:>6.2f}x {swc / sic:>6.2f}x",
            flush=True,
        )
    print(f"load average after: {_load()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,64,256,1024")
    ap.add_argument("--steps", type=int, default=200, help="steps per repeat (batched)")
    ap.add_argument("--sync-steps", type=int, default=20, help="steps per repeat (SyncVectorEnv)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--mix", choices=("uniform", "moves"), default="uniform", help="action mix (see above)")
    ap.add_argument("--pairs", type=int, default=1, help="K > 1: the several-pairs env (see above)")
    ap.add_argument(
        "--kernel", choices=("auto", "numba", "numpy"), default="auto", help="SwarmScanEnv's step kernel"
    )
    args = ap.parse_args()
    if args.pairs > 1:
        main_pairs(args)
        return
    cfg = EnvConfig()
    print(
        f"config: world {cfg.world.shape}, window {cfg.window_vox}, pool {cfg.world_pool_size}, actions {args.mix}"
    )
    print(f"load average before: {_load()}")
    print(
        f"{'N':>6} {'batched/s':>11} {'(cpu)':>11} {'SyncVectorEnv/s':>16} {'(cpu)':>9} {'ratio':>7} {'(cpu)':>7}"
    )
    for n in (int(x) for x in args.sizes.split(",")):
        b, bc = bench_batched(cfg, n, args.steps, args.repeats, args.mix)
        s, sc = bench_sync(cfg, n, max(args.sync_steps, 200 // max(n, 1)), args.repeats, args.mix)
        print(
            f"{n:>6} {b:>11,.0f} {bc:>11,.0f} {s:>16,.0f} {sc:>9,.0f} {b / s:>6.1f}x {bc / sc:>6.1f}x",
            flush=True,
        )
    print(f"load average after: {_load()}")


def _load() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "n/a"


if __name__ == "__main__":
    main()
