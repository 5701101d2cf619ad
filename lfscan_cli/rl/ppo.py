"""PPO (clipped surrogate, GAE, value loss, entropy bonus) on the batched scan environment.

One readable algorithm in the manner of CleanRL's ppo.py: every setting lives in one dataclass with a
one-line doc, rollout storage is preallocated as (steps, envs, ...) tensors, and `train` runs the
loop top to bottom: collect `rollout_steps` steps in all environments, compute advantages, then
`update_epochs` passes of minibatch updates. Invalid actions (moves into terrain or out of the grid)
are masked out of the policy, so the agent samples only actions the environment would carry out.

Several pairs (`env.pairs = K > 1`) or campaign episodes (`env.campaign_sorties > 1`): the envs are a SwarmScanEnv of N worlds x K
pairs and every pair is an agent of ONE shared policy acting on its own observation (decentralised
execution). The rollout is (steps, N * K) like N * K single-agent envs; GAE runs per agent (a pair's
sortie ends with `done`, so nothing after it is bootstrapped into it); samples where a pair was idle
(its sortie over while other pairs of its world still fly: the env ignored its action) are dropped
before the update, so they enter neither the losses nor the statistics of updates.csv. With one pair
and no campaign the env is BatchedScanEnv and every sample counts: the shipped recipe's numbers. One pair
with `[gas]` is BatchedScanEnv with or without a campaign (its campaign sorties carry the gas memory too).

Exact resume: a checkpoint is written only between updates (never mid-rollout) and holds the
network, the optimizer moments, torch's RNG, the environment's arrays and generator, and the
current observation; continuing from it gives the same numbers as a run that never stopped.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.env.actions import NUM_ACTIONS
from lfscan_cli.env.config import EVAL_WORLD_SEED
from lfscan_cli.env.observation import MAP_CHANNELS, valid_action_mask
from lfscan_cli.errors import TrainError
from lfscan_cli.rl.features import extra_vec_size, policy_vec, return_shield
from lfscan_cli.rl.gae import compute_gae
from lfscan_cli.rl.network import ActorCritic, NetworkConfig, masked_logits
from lfscan_cli.rl.train_log import METRIC_COLUMNS, UPDATE_COLUMNS, RunLog, UpdateStats

__all__ = [
    "METRIC_COLUMNS",
    "UPDATE_COLUMNS",
    "PPOConfig",
    "Progress",
    "TrainConfig",
    "TrainResult",
    "TrainSettings",
    "UpdateStats",
    "train",
]

MAX_BATCH = 1 << 20
"""Most samples one rollout may hold (rollout_steps x num_envs)."""


@dataclass
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's best, discount 0.9, lr 1e-4, clip 0.2)."""

    TABLE: ClassVar[str] = "ppo"

    gamma: float = setting(0.9, gt=0.0, le=1.0)
    """Discount factor per env step."""
    gae_lambda: float = setting(0.95, ge=0.0, le=1.0)
    """GAE lambda: 0 = one-step TD advantages, 1 = Monte Carlo."""
    lr: float = setting(1e-4, gt=0.0, le=1.0)
    """Adam learning rate."""
    lr_anneal: bool = False
    """Decay the learning rate linearly from `lr` to 0 over the budget (as CleanRL's PPO)."""
    clip_coef: float = setting(0.2, gt=0.0, le=10.0)
    """PPO ratio clip range (and value clip range when clip_vloss)."""
    ent_coef: float = setting(0.01, ge=0.0, le=100.0)
    """Weight of the entropy bonus."""
    vf_coef: float = setting(0.5, ge=0.0, le=100.0)
    """Weight of the value loss."""
    max_grad_norm: float = setting(0.5, gt=0.0, le=1e6)
    """Global gradient norm clip."""
    rollout_steps: int = setting(64, ge=1, le=100_000)
    """Env steps per environment between updates."""
    update_epochs: int = setting(4, ge=1, le=1000)
    """Passes over each rollout."""
    minibatches: int = setting(4, ge=1, le=MAX_BATCH)
    """Minibatches per pass (batch = rollout_steps * num_envs)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    clip_vloss: bool = False
    """Clip the value update like the policy update (off: returns here are tens of reward units)."""
    reward_scale: float = setting(0.1, gt=0.0, le=1e6)
    """Rewards are multiplied by this for learning (keeps value errors near 1, so the value loss does
    not dominate the shared trunk's clipped gradient); metrics report unscaled rewards."""
    adam_eps: float = setting(1e-5, gt=0.0, le=1.0)
    """Adam epsilon."""
    target_kl: float | None = setting(None, gt=0.0, le=10.0)
    """Stop an update's epochs early once the approximate KL to the rollout policy exceeds this
    (None = never; CleanRL's `target_kl`)."""

    def __post_init__(self) -> None:
        check(self)


@dataclass
class TrainSettings:
    """Budget, parallelism and bookkeeping of a training run."""

    TABLE: ClassVar[str] = "train"

    episodes: int = setting(3000, ge=1, le=10**9)
    """Budget in finished episodes (ignored when env_steps is set)."""
    env_steps: int | None = setting(None, ge=1, le=10**13)
    """Budget in env steps summed over all environments (overrides episodes)."""
    num_envs: int = setting(32, ge=1, le=4096)
    """Environments stepped together in one batch."""
    seed: int = setting(0, ge=0, le=2**62)
    """Seed of the network init, the action sampling and the training worlds."""
    torch_threads: int = setting(1, ge=1, le=256)
    """torch intra-op threads (1 is robust on a shared 2-core machine)."""
    policy_return_shield_steps: float | None = setting(None, ge=0.0, le=1000.0)
    """`network.return_shield_steps` of the policy folders the run writes (None = the training value):
    the shipped recipe trains without the return shield and flies with it (1.5)."""
    tensorboard: bool = True
    """Write TensorBoard event files of the training health to RUN/tb (view: tensorboard --logdir RUN)."""
    init_policy: str | None = None
    """Policy folder whose weights start the network (fine-tuning; its shapes must fit this config;
    None = a fresh orthogonal init). A resumed run continues from its checkpoint instead."""
    checkpoint_every_s: float = setting(60.0, ge=0.0, le=1e6)
    """Wall seconds between checkpoints (0 = after every update; one is also written after the first
    update and at the end)."""

    def __post_init__(self) -> None:
        check(self)


@dataclass
class TrainConfig:
    """Everything a run needs; stored in the run folder as config.json."""

    TABLE: ClassVar[str] = ""  # its tables are [world]/[env], [ppo], [network], [train]

    env: EnvConfig = field(default_factory=EnvConfig)
    """The scan environment (with its world generator)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO hyperparameters."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Actor-critic architecture."""
    train: TrainSettings = field(default_factory=TrainSettings)
    """Budget and bookkeeping."""

    def __post_init__(self) -> None:
        """The rules that span tables (each table checked its own fields when it was built)."""
        check(self)
        env, ppo, net, ts = self.env, self.ppo, self.network, self.train
        if env.world_seed + env.world_pool_size > EVAL_WORLD_SEED:
            raise invalid(
                self,
                "env.world_seed",
                f"+ env.world_pool_size must stay below {EVAL_WORLD_SEED} (evaluation worlds start there)",
            )
        batch = ppo.rollout_steps * ts.num_envs * env.pairs
        if batch > MAX_BATCH:
            raise invalid(
                self,
                "ppo.rollout_steps",
                f"x train.num_envs x env.pairs ({batch:,}) must be at most {MAX_BATCH:,} samples",
            )
        if ppo.minibatches > batch:
            raise invalid(
                self,
                "ppo.minibatches",
                f"({ppo.minibatches}) must be at most rollout_steps * num_envs * pairs ({batch})",
            )
        if net.center_vox > env.window_vox:
            raise invalid(
                self,
                "network.center_vox",
                f"({net.center_vox}) must not exceed env.window_vox ({env.window_vox})",
            )


@dataclass
class TrainResult:
    """What a (possibly interrupted) run achieved."""

    model: ActorCritic
    episodes: int
    env_steps: int
    updates: int
    wall_s: float
    env_steps_per_s: float
    final_reward_mean: float
    final_coverage_mean: float
    interrupted: bool
    run_dir: Path | None = None


@dataclass
class Progress:
    """A snapshot handed to the progress callback after each update."""

    episodes: int
    env_steps: int
    reward_mean: float
    coverage_mean: float
    env_steps_per_s: float
    model: ActorCritic | None = None
    """The live network (evaluate it in eval mode, hand it back in train mode)."""
    update: UpdateStats | None = None
    """The health of the update that just ran."""


def budget_done(settings: TrainSettings, episodes: int, env_steps: int) -> bool:
    if settings.env_steps is not None:
        return env_steps >= settings.env_steps
    return episodes >= settings.episodes


def budget_fraction(settings: TrainSettings, episodes: int, env_steps: int) -> float:
    """How much of the budget is spent, in [0, 1]."""
    if settings.env_steps is not None:
        return min(env_steps / max(settings.env_steps, 1), 1.0)
    return min(episodes / max(settings.episodes, 1), 1.0)


def make_envs(config: TrainConfig):
    """The training envs: BatchedScanEnv of num_envs pairs (one pair, no campaign: the shipped recipe;
    one pair with `[gas]`, campaign or not: BatchedScanEnv's campaign sorties carry the map and the gas
    memory), else (`env.pairs` > 1 or `env.campaign_sorties` > 1: later sorties start from the map the
    earlier ones of their world measured) a SwarmScanEnv of num_envs worlds x env.pairs pairs."""
    ts = config.train
    if config.env.pairs == 1 and (config.env.campaign_sorties == 1 or config.env.gas is not None):
        return BatchedScanEnv(config.env, ts.num_envs, ts.seed)
    from lfscan_cli.env.swarm import SwarmScanEnv

    return SwarmScanEnv(config.env, ts.num_envs, config.env.pairs, ts.seed)


def policy_map_channels(env: EnvConfig) -> int:
    """Map channels the policy of an env config reads: one pair the single-pair three (a SwarmScanEnv's
    other-pairs channel is empty then), several pairs all of SwarmScanEnv's (other pairs' UAVs too)."""
    if env.pairs == 1:
        return len(MAP_CHANNELS)
    from lfscan_cli.env.swarm import SWARM_CHANNELS

    return len(SWARM_CHANNELS)


def make_model(config: TrainConfig, envs: BatchedScanEnv) -> ActorCritic:
    spaces = envs.observation_space
    map_shape = (policy_map_channels(config.env), *tuple(spaces["map"].shape[2:]))
    vec_dim = int(spaces["vec"].shape[1]) + extra_vec_size(
        config.network.lookahead, config.network.battery_steps, config.network.unmeasured_pull
    )
    return ActorCritic(map_shape, vec_dim, config.network)


def train(
    config: TrainConfig,
    envs: BatchedScanEnv,
    *,
    run_dir: Path | None = None,
    resume: bool = False,
    on_progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_checkpoint: Callable[[ActorCritic, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train an actor-critic with PPO on `envs` until the budget in `config.train` is spent.

    The budget is checked after every env step: a step budget ends at the first batch step that
    reaches it (at most num_envs - 1 steps past it), an episode budget at the step where the
    episodes finished reach it (at most num_envs - 1 past it); the rollout cut there still gets its
    update. With `run_dir`, per-episode metrics go to `run_dir/metrics.csv`, per-update health to
    `run_dir/updates.csv` and (with `train.tensorboard`) TensorBoard event files in `run_dir/tb/`;
    checkpoints to `run_dir/checkpoint.safetensors` (atomically: after the first update, every
    `checkpoint_every_s`, and at the end), each followed by `on_checkpoint(model, counters)`.
    `resume=True` continues from the checkpoint. `should_stop` is polled between updates; when it
    returns True a checkpoint is written and the result comes back with `interrupted=True`.
    A write that fails (a full disk) is a TrainError; the previous checkpoint stays intact.
    """
    from lfscan_cli.rl import checkpoint as ckpt

    ts, pc = config.train, config.ppo
    torch.set_num_threads(max(1, ts.torch_threads))
    n, t_steps = envs.num_envs, pc.rollout_steps
    batch = n * t_steps
    if batch % pc.minibatches:
        raise TrainError(f"rollout_steps*num_envs ({batch}) must divide into {pc.minibatches} minibatches")

    torch.manual_seed(ts.seed)
    model = make_model(config, envs)
    if ts.init_policy is not None and not resume:
        init_from_policy(model, ts.init_policy)
    optimizer = torch.optim.Adam(model.parameters(), lr=pc.lr, eps=pc.adam_eps)

    episodes = env_steps = updates = 0
    recent_reward: deque[float] = deque(maxlen=100)
    recent_cov: deque[float] = deque(maxlen=100)
    wall_before = 0.0
    log = RunLog(run_dir, ts.tensorboard) if run_dir is not None else None
    if resume:
        if run_dir is None:
            raise TrainError("resume needs a run folder")
        saved = ckpt.load_checkpoint(run_dir / ckpt.CHECKPOINT_NAME, model, optimizer, envs)
        episodes, env_steps, updates = saved["episodes"], saved["env_steps"], saved["updates"]
        wall_before = saved["wall_s"]
        recent_reward.extend(saved["recent_reward"])
        recent_cov.extend(saved["recent_coverage"])
        obs = envs.obs
    else:
        obs = envs.reset(seed=ts.seed)
    if log is not None:
        log.open(resume, episodes, updates, env_steps)

    lookahead, battery_steps = config.network.lookahead, config.network.battery_steps
    pull = config.network.unmeasured_pull
    shield_steps = config.network.return_shield_steps
    budget_steps, budget_episodes = ts.env_steps, (ts.episodes if ts.env_steps is None else None)

    channels = model.map_shape[0]
    # One pair in BatchedScanEnv: every row acts at every step. SwarmScanEnv: `acted` says which did.
    swarm = hasattr(envs, "acted")

    def inputs() -> tuple[Any, np.ndarray]:
        """The scan state and valid-action mask of the current step (SwarmScanEnv builds its state
        afresh at each access: once per step here)."""
        if not swarm:
            return envs.state, envs.action_masks()
        st = envs.state
        return st, valid_action_mask(st, envs.config)

    def obs_tensors(o: dict[str, np.ndarray], st: Any, mask: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        # The map goes through the encoder's weight-free part here, once per sample, so the update
        # epochs start from its output (for `pool`, the pooled window; otherwise the float map).
        m = o["map"] if o["map"].shape[1] == channels else o["map"][:, :channels]
        return model.encode_input(torch.from_numpy(m)), torch.from_numpy(
            policy_vec(o["vec"], st, envs.config, lookahead, battery_steps, mask, pull)
        )

    st0, mask0 = inputs()
    enc0, vec0 = obs_tensors(obs, st0, mask0)
    store_enc = torch.zeros((t_steps, *enc0.shape), dtype=torch.float32)
    store_vec = torch.zeros((t_steps, *vec0.shape), dtype=torch.float32)
    store_mask = torch.zeros((t_steps, n, NUM_ACTIONS), dtype=torch.bool)
    store_act = torch.zeros((t_steps, n), dtype=torch.int64)
    store_logp = torch.zeros((t_steps, n))
    store_rew = torch.zeros((t_steps, n))
    store_done = torch.zeros((t_steps, n))
    store_val = torch.zeros((t_steps, n))
    store_active = np.ones((t_steps, n), dtype=bool)  # the row's action was carried out (not idle)
    finished_at = np.zeros(t_steps, dtype=np.int64)  # episodes that ended at each rollout step
    acted_cum = np.zeros(t_steps, dtype=np.int64)  # agent steps of the rollout up to each step

    t0 = time.perf_counter()
    steps_at_start = env_steps
    last_ckpt = t0
    interrupted = False

    def wall() -> float:
        return wall_before + time.perf_counter() - t0

    def save() -> None:
        if run_dir is None:
            return
        counters = dict(
            episodes=episodes,
            env_steps=env_steps,
            updates=updates,
            wall_s=wall(),
            recent_reward=list(recent_reward),
            recent_coverage=list(recent_cov),
        )
        path = run_dir / ckpt.CHECKPOINT_NAME
        try:
            if log is not None:
                log.flush()
            ckpt.save_checkpoint(path, model, optimizer, envs, counters)
            if on_checkpoint is not None:
                on_checkpoint(model, counters)
        except OSError as e:
            kept = f"; the checkpoint of an earlier update in {path} is intact" if path.is_file() else ""
            raise TrainError(f"cannot write to the run folder {run_dir}: {e.strerror or e}{kept}") from None

    try:
        while not budget_done(ts, episodes, env_steps):
            if should_stop is not None and should_stop():
                interrupted = True
                break
            if pc.lr_anneal:  # the fraction of the budget left when this rollout starts
                for group in optimizer.param_groups:
                    group["lr"] = pc.lr * (1.0 - budget_fraction(ts, episodes, env_steps))
            # --- rollout (cut at the step where the budget is reached) -------------------------
            steps = t_steps
            finished = acted_total = 0
            for t in range(t_steps):
                st, mask = inputs()
                e, v = obs_tensors(obs, st, mask)
                store_enc[t].copy_(e)
                store_vec[t].copy_(v)
                if shield_steps > 0:
                    mask = return_shield(mask, st, envs.config, shield_steps)
                store_mask[t].copy_(torch.from_numpy(mask))
                # inference_mode skips autograd's version counters too (~20% of a rollout forward).
                with torch.inference_mode():
                    logits, value = model.forward_encoded(store_enc[t], store_vec[t])
                    logp_all = torch.log_softmax(masked_logits(logits, store_mask[t]), dim=-1)
                    action = torch.multinomial(logp_all.exp(), 1).squeeze(-1)
                store_act[t] = action
                store_logp[t] = logp_all.gather(1, action[:, None]).squeeze(-1)
                store_val[t] = value
                obs, reward, terminated, truncated = envs.step(action.numpy())
                if swarm:
                    store_active[t] = envs.acted
                    acted_total += int(np.count_nonzero(envs.acted))
                else:
                    acted_total += n
                acted_cum[t] = acted_total
                done = terminated | truncated
                store_rew[t].copy_(torch.from_numpy(reward.astype(np.float32) * np.float32(pc.reward_scale)))
                store_done[t].copy_(torch.from_numpy(done.astype(np.float32)))
                finished_at[t] = np.count_nonzero(done)
                finished += int(finished_at[t])
                if (budget_steps is not None and env_steps + acted_total >= budget_steps) or (
                    budget_episodes is not None and episodes + finished >= budget_episodes
                ):
                    steps = t + 1
                    break
            stats = envs.pop_episode_stats()
            ended_at = env_steps + np.repeat(acted_cum[:steps], finished_at[:steps])
            env_steps += int(acted_cum[steps - 1])
            for i in range(len(stats["reward"])):
                episodes += 1
                recent_reward.append(float(stats["reward"][i]))
                recent_cov.append(float(stats["coverage"][i]))
                if log is not None:
                    log.episode(episodes, int(ended_at[i]), stats, i)
            # --- advantages ----------------------------------------------------------------
            with torch.inference_mode():
                e, v = obs_tensors(obs, *inputs())
                _, last_val = model.forward_encoded(e, v)
            adv, ret = compute_gae(
                store_rew[:steps], store_val[:steps], store_done[:steps], last_val, pc.gamma, pc.gae_lambda
            )
            # --- update --------------------------------------------------------------------
            size = steps * n
            b_enc = store_enc[:steps].reshape(size, *store_enc.shape[2:])
            b_vec = store_vec[:steps].reshape(size, -1)
            b_mask = store_mask[:steps].reshape(size, -1)
            b_act, b_logp = store_act[:steps].reshape(-1), store_logp[:steps].reshape(-1)
            b_adv, b_ret, b_val = adv.reshape(-1), ret.reshape(-1), store_val[:steps].reshape(-1)
            active = store_active[:steps].reshape(-1)
            if not active.all():  # idle pairs' samples leave the batch: no loss, no statistics
                keep = torch.from_numpy(np.flatnonzero(active))
                b_enc, b_vec, b_mask = b_enc[keep], b_vec[keep], b_mask[keep]
                b_act, b_logp, b_adv, b_ret, b_val = (x[keep] for x in (b_act, b_logp, b_adv, b_ret, b_val))
                size = len(keep)
            sums: dict[str, float] = {}
            count = epochs = 0
            for _ in range(pc.update_epochs):
                perm = torch.randperm(size)
                epoch_kl = []
                for idx in torch.tensor_split(perm, min(pc.minibatches, size)):
                    loss, info = ppo_loss(
                        model,
                        b_enc[idx],
                        b_vec[idx],
                        b_mask[idx],
                        b_act[idx],
                        b_logp[idx],
                        b_adv[idx],
                        b_ret[idx],
                        b_val[idx],
                        pc,
                    )
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), pc.max_grad_norm)
                    optimizer.step()
                    for k, x in info.items():
                        sums[k] = sums.get(k, 0.0) + x
                    count += 1
                    epoch_kl.append(info["approx_kl"])
                epochs += 1
                if pc.target_kl is not None and float(np.mean(epoch_kl)) > pc.target_kl:
                    break  # CleanRL's early stop: the policy moved far enough for this rollout
            updates += 1
            now = time.perf_counter()
            rate = (env_steps - steps_at_start) / max(now - t0, 1e-9)
            health = UpdateStats(
                update=updates,
                env_steps=env_steps,
                episodes=episodes,
                policy_loss=sums["policy_loss"] / count,
                value_loss=sums["value_loss"] / count,
                entropy=sums["entropy"] / count,
                approx_kl=sums["approx_kl"] / count,
                old_approx_kl=sums["old_approx_kl"] / count,
                clipfrac=sums["clipfrac"] / count,
                explained_variance=explained_variance(b_val, b_ret),
                learning_rate=float(optimizer.param_groups[0]["lr"]),
                epochs=epochs,
                rollout_steps=steps,
                steps_per_s=rate,
                wall_s=wall(),
            )
            if log is not None:
                log.update(health)
            if on_progress is not None:
                on_progress(
                    Progress(
                        episodes=episodes,
                        env_steps=env_steps,
                        reward_mean=_mean(recent_reward),
                        coverage_mean=_mean(recent_cov),
                        env_steps_per_s=rate,
                        model=model,
                        update=health,
                    )
                )
            # The first checkpoint right after the first update: a run stopped early can be resumed.
            if run_dir is not None and (updates == 1 or now - last_ckpt >= ts.checkpoint_every_s):
                save()
                last_ckpt = now
        save()
    except OSError as e:
        raise TrainError(f"cannot write to the run folder {run_dir}: {e.strerror or e}") from None
    finally:
        if log is not None:
            log.close()
    elapsed = time.perf_counter() - t0
    return TrainResult(
        model=model,
        episodes=episodes,
        env_steps=env_steps,
        updates=updates,
        wall_s=wall(),
        env_steps_per_s=(env_steps - steps_at_start) / max(elapsed, 1e-9),
        final_reward_mean=_mean(recent_reward),
        final_coverage_mean=_mean(recent_cov),
        interrupted=interrupted,
        run_dir=run_dir,
    )


def init_from_policy(model: ActorCritic, folder: str | Path) -> None:
    """Load a policy folder's weights into `model` (fine-tuning); TrainError if they do not fit.

    The run's network may read more than the source's: `vec` features appended at its end, or map
    channels appended (a one-pair policy, 3 channels, starting a K-pair run, 4). The first layer's
    weights for those new inputs start at zero, so the network begins as the source policy. Only for
    the weight-free encoders (`pool`, `flat`); everything else must match exactly.
    """
    from lfscan_cli.errors import PolicyError
    from lfscan_cli.rl.policy import load_policy

    try:
        src = load_policy(folder).model
    except PolicyError as e:
        raise TrainError(f"train.init_policy: {e}") from None
    grows = src.map_shape != model.map_shape or src.vec_dim != model.vec_dim
    if (
        src.map_shape[1:] != model.map_shape[1:]
        or src.map_shape[0] > model.map_shape[0]
        or src.vec_dim > model.vec_dim
        or src.config.encoder != model.config.encoder
        or (grows and model.config.encoder == "conv3d")
    ):
        raise TrainError(
            f"train.init_policy {folder}: its network (map {src.map_shape}, vec {src.vec_dim}, "
            f"{src.config.encoder}) does not fit this run's (map {model.map_shape}, vec {model.vec_dim}, "
            f"{model.config.encoder})"
        )
    want = model.state_dict()
    got = dict(src.state_dict())
    first = "trunk.0.weight"
    if grows and first in got and first in want:
        cols = _input_columns(src, model)
        w = torch.zeros_like(want[first])
        w[:, cols] = got[first]
        got[first] = w
    bad = [k for k in want if k not in got or got[k].shape != want[k].shape]
    if bad or set(got) != set(want):
        raise TrainError(f"train.init_policy {folder}: its weights do not fit this run's network ({bad[:1]})")
    model.load_state_dict(got, strict=True)


def _input_columns(src: ActorCritic, dst: ActorCritic) -> torch.Tensor:
    """For each first-layer input of `src`, the index of the same input in `dst` (which reads the same
    map channels and vec features plus some appended): found by encoding one channel at a time."""

    def channel_cols(m: ActorCritic) -> list[torch.Tensor]:
        out = []
        for c in range(m.map_shape[0]):
            probe = torch.zeros((1, *m.map_shape))
            probe[0, c] = 1.0
            out.append(torch.nonzero(m.encode_input(probe)[0]).reshape(-1))
        return out

    s_cols, d_cols = channel_cols(src), channel_cols(dst)
    s_enc = int(src.encode_input(torch.zeros((1, *src.map_shape))).shape[1])
    d_enc = int(dst.encode_input(torch.zeros((1, *dst.map_shape))).shape[1])
    index = torch.empty(s_enc + src.vec_dim, dtype=torch.int64)
    for sc, dc in zip(s_cols, d_cols, strict=False):
        if len(sc) != len(dc):
            raise TrainError("train.init_policy: the map encoders lay out a channel differently")
        index[sc] = dc
    index[s_enc:] = d_enc + torch.arange(src.vec_dim)
    return index


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 - Var(returns - values) / Var(returns); NaN when the returns do not vary."""
    var = float(returns.var()) if returns.numel() > 1 else 0.0
    if var == 0.0:
        return float("nan")
    return 1.0 - float((returns - values).var()) / var


def ppo_loss(
    model: ActorCritic,
    enc_in: torch.Tensor,
    vec_obs: torch.Tensor,
    mask: torch.Tensor,
    actions: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    old_values: torch.Tensor,
    pc: PPOConfig,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The PPO objective on one minibatch: clipped surrogate + vf_coef * value loss - ent_coef * entropy.

    `enc_in` is `model.encode_input(map)` of the minibatch's observations. The dict holds the
    minibatch's policy_loss, value_loss, entropy, approx_kl, old_approx_kl and clipfrac.
    """
    logits, values = model.forward_encoded(enc_in, vec_obs)
    logp_all = torch.log_softmax(masked_logits(logits, mask), dim=-1)
    new_logp = logp_all.gather(1, actions[:, None]).squeeze(-1)
    # Masked actions have probability ~0, so they add nothing to the entropy.
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    if pc.norm_adv and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg = clipped_surrogate(new_logp, old_logp, advantages, pc.clip_coef)
    vl = value_loss(values, old_values, returns, pc.clip_coef if pc.clip_vloss else None)
    loss = pg + pc.vf_coef * vl - pc.ent_coef * entropy
    with torch.no_grad():
        log_ratio = new_logp - old_logp
        ratio = log_ratio.exp()
        approx_kl = ((ratio - 1) - log_ratio).mean()
        old_approx_kl = (-log_ratio).mean()
        clipfrac = ((ratio - 1.0).abs() > pc.clip_coef).float().mean()
    return loss, {
        "policy_loss": pg.item(),
        "value_loss": vl.item(),
        "entropy": entropy.item(),
        "approx_kl": approx_kl.item(),
        "old_approx_kl": old_approx_kl.item(),
        "clipfrac": clipfrac.item(),
    }


def clipped_surrogate(
    new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, clip: float
) -> torch.Tensor:
    """The negated PPO-clip objective: mean of -min(r A, clip(r, 1-c, 1+c) A), r = pi/pi_old."""
    ratio = (new_logp - old_logp).exp()
    return torch.max(-advantages * ratio, -advantages * ratio.clamp(1 - clip, 1 + clip)).mean()


def value_loss(
    values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip: float | None
) -> torch.Tensor:
    """0.5 * squared error to the returns; with `clip`, the pessimistic max of clipped/unclipped."""
    unclipped = (values - returns) ** 2
    if clip is None:
        return 0.5 * unclipped.mean()
    clipped = (old_values + (values - old_values).clamp(-clip, clip) - returns) ** 2
    return 0.5 * torch.max(unclipped, clipped).mean()


def _mean(xs: Any) -> float:
    return float(np.mean(list(xs))) if len(xs) else float("nan")
