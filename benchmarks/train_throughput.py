"""PPO training env steps/s: lfscan's batched PPO against Stable-Baselines3 PPO, same work, one run.

Both train the same actor-critic (by default the network of `--config`, the shipped policy's:
encoder + `depth` hidden layers shared by the policy and value heads; in SB3 as a features extractor
with empty pi/vf nets, so SB3 runs lfscan's layers, encoder included) with the same PPO
settings (rollout 64 steps x N envs, 4 epochs, 4 minibatches, gamma, lambda, clip, entropy and value
coefficients, grad clip, lr) on the same env config. lfscan steps all N pairs in one
BatchedScanEnv and also masks invalid actions and computes its one-step lookahead features
(extra work SB3 does not do; `--no-lookahead` turns the features off); SB3 steps N gymnasium
envs (`lfscan/LeaderFollowerScan-v0`) in its DummyVecEnv. Both use one torch thread by default.
Figures: wall-clock and CPU-time (process time) steps/s - on a shared machine the CPU-time rate is
what a core of its own would give.

Second part (`--time-to-lawnmower`): trains lfscan with `--config` from scratch and evaluates the
deterministic policy on 100 held-out worlds every `--eval-every` env steps; prints the training wall
time (evaluation excluded) until its mean coverage first exceeds the lawnmower baseline's.

    .venv/bin/python benchmarks/train_throughput.py [--steps 65536] [--num-envs 32] [--threads 1] [--repeats 3]
    .venv/bin/python benchmarks/train_throughput.py --time-to-lawnmower [--max-steps 1000000]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.rl.network import ActorCritic
from lfscan_cli.rl.ppo import PPOConfig, TrainConfig, TrainSettings, train


def bench_lfscan(cfg: TrainConfig) -> tuple[float, float]:
    envs = BatchedScanEnv(cfg.env, cfg.train.num_envs, cfg.train.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    r = train(cfg, envs)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return r.env_steps / wall, r.env_steps / cpu


def bench_sb3(cfg: TrainConfig) -> tuple[float, float]:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.common.vec_env import DummyVecEnv

    import lfscan_cli.env  # noqa: F401 - registers the gymnasium id

    pc, n = cfg.ppo, cfg.train.num_envs
    net = cfg.network

    class Extractor(BaseFeaturesExtractor):
        """lfscan's encoder + trunk as an SB3 features extractor (same layers, same sizes)."""

        def __init__(self, space) -> None:
            super().__init__(space, features_dim=net.hidden)
            self.ac = ActorCritic(space["map"].shape, space["vec"].shape[0], net)

        def forward(self, obs):
            return self.ac.features(obs["map"].float(), obs["vec"].float())

    def make(i: int):
        def _f():
            env = gym.make("lfscan/LeaderFollowerScan-v0", config=cfg.env)
            env.reset(seed=cfg.train.seed + i)
            return env

        return _f

    venv = DummyVecEnv([make(i) for i in range(n)])
    model = PPO(
        "MultiInputPolicy",
        venv,
        # SB3 calls a schedule with the remaining fraction of training (1 -> 0): lfscan's lr_anneal.
        learning_rate=(lambda remaining: pc.lr * remaining) if pc.lr_anneal else pc.lr,
        n_steps=pc.rollout_steps,
        batch_size=pc.rollout_steps * n // pc.minibatches,
        n_epochs=pc.update_epochs,
        gamma=pc.gamma,
        gae_lambda=pc.gae_lambda,
        clip_range=pc.clip_coef,
        ent_coef=pc.ent_coef,
        vf_coef=pc.vf_coef,
        max_grad_norm=pc.max_grad_norm,
        normalize_advantage=pc.norm_adv,
        policy_kwargs=dict(
            features_extractor_class=Extractor,
            net_arch=dict(pi=[], vf=[]),
            share_features_extractor=True,
            normalize_images=False,
        ),
        seed=cfg.train.seed,
        device="cpu",
        verbose=0,
    )
    steps = cfg.train.env_steps
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return steps / wall, steps / cpu


def time_to_lawnmower(args) -> None:
    from lfscan_cli.rl.evaluate import evaluate
    from lfscan_cli.rl.policy import LearnedPolicy, make_baseline
    from lfscan_cli.rl.run import load_train_config, with_overrides

    cfg = with_overrides(load_train_config(args.config), env_steps=args.max_steps, threads=args.threads)
    lawn = evaluate(make_baseline("lawnmower", cfg.env, 0), cfg.env, episodes=100).summary()
    target = float(lawn["coverage_mean"])
    print(f"lawnmower coverage on 100 held-out worlds: {target:.4f} {lawn['coverage_ci95']}")
    envs = BatchedScanEnv(cfg.env, cfg.train.num_envs, cfg.train.seed)
    state = {"next": args.eval_every, "eval_s": 0.0, "t0": time.perf_counter(), "hit": None}

    def on_progress(p) -> None:
        if p.env_steps < state["next"] or state["hit"] is not None:
            return
        state["next"] += args.eval_every
        t = time.perf_counter()
        pol = LearnedPolicy(p.model, cfg.env, cfg.network)
        s = evaluate(pol, cfg.env, episodes=100).summary()
        p.model.train()
        state["eval_s"] += time.perf_counter() - t
        train_s = time.perf_counter() - state["t0"] - state["eval_s"]
        print(f"  {p.env_steps:>8d} steps  {train_s:7.1f} s training  coverage {s['coverage_mean']:.4f}")
        if s["coverage_mean"] > target:
            state["hit"] = (p.env_steps, train_s, s["coverage_mean"])

    train(cfg, envs, on_progress=on_progress, should_stop=lambda: state["hit"] is not None)
    if state["hit"] is None:
        print(f"did not beat the lawnmower within {args.max_steps} env steps")
    else:
        steps, secs, cov = state["hit"]
        print(
            f"first beat the lawnmower after {steps} env steps, {secs:.0f} s of training (coverage {cov:.4f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=65536, help="env steps per trainer")
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="alternating runs of each trainer (medians)")
    ap.add_argument("--no-lookahead", action="store_true", help="lfscan without its lookahead features")
    ap.add_argument(
        "--encoder",
        choices=("conv3d", "flat", "pool"),
        default=None,
        help="map encoder of both (default: the --config file's, i.e. the shipped policy's network)",
    )
    ap.add_argument("--hidden", type=int, default=None, help="hidden width of both (default: --config's)")
    ap.add_argument("--time-to-lawnmower", action="store_true")
    ap.add_argument("--config", default="policies/default/train.toml")
    ap.add_argument("--max-steps", type=int, default=1_000_000)
    ap.add_argument("--eval-every", type=int, default=32768)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.time_to_lawnmower:
        time_to_lawnmower(args)
        return
    from lfscan_cli.rl.run import load_train_config

    net = load_train_config(args.config).network
    net = dataclasses.replace(
        net,
        lookahead=net.lookahead and not args.no_lookahead,
        encoder=args.encoder or net.encoder,
        hidden=args.hidden or net.hidden,
    )
    cfg = TrainConfig(
        env=EnvConfig(),
        ppo=PPOConfig(),
        network=net,
        train=TrainSettings(env_steps=args.steps, num_envs=args.num_envs, torch_threads=args.threads),
    )
    sb3_cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, lookahead=False))
    print(
        f"{args.steps} env steps, {args.num_envs} envs, {args.threads} torch thread(s), network {cfg.network}"
    )
    print(f"load average before: {_load()}")
    rows = []
    for r in range(args.repeats):  # alternating, so both see the same machine load
        lf_wall, lf_cpu = bench_lfscan(cfg)
        sb_wall, sb_cpu = bench_sb3(sb3_cfg)
        rows.append((lf_wall, lf_cpu, sb_wall, sb_cpu))
        print(
            f"run {r + 1}: lfscan {lf_wall:6.0f} steps/s wall {lf_cpu:6.0f} CPU | "
            f"SB3 {sb_wall:6.0f} wall {sb_cpu:6.0f} CPU | ratio {lf_wall / sb_wall:4.2f}x wall "
            f"{lf_cpu / sb_cpu:4.2f}x CPU",
            flush=True,
        )
    med = [statistics.median(col) for col in zip(*rows, strict=True)]
    ratio_wall = statistics.median(r[0] / r[2] for r in rows)
    ratio_cpu = statistics.median(r[1] / r[3] for r in rows)
    print(f"median of {len(rows)} runs:")
    print(f"lfscan train      : {med[0]:8.0f} steps/s wall  {med[1]:8.0f} steps/s CPU")
    print(f"SB3 PPO (Dummy)   : {med[2]:8.0f} steps/s wall  {med[3]:8.0f} steps/s CPU")
    print(f"ratio lfscan/SB3  : {ratio_wall:8.2f} x wall      {ratio_cpu:8.2f} x CPU")
    print(f"load average after: {_load()}")


def _load() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "n/a"


if __name__ == "__main__":
    main()
