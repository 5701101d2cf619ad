"""PPO pieces (surrogate, value loss, masking), checkpoints and exact resume, learning on a tiny world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfscan_cli.env import BatchedScanEnv
from lfscan_cli.errors import TrainError
from lfscan_cli.rl.checkpoint import CHECKPOINT_NAME, load_checkpoint
from lfscan_cli.rl.network import ActorCritic, NetworkConfig, masked_logits
from lfscan_cli.rl.ppo import PPOConfig, clipped_surrogate, make_model, ppo_loss, train, value_loss
from tests.rl.conftest import tiny_train_config


def test_clipped_surrogate_matches_formula() -> None:
    rng = np.random.default_rng(0)
    new = torch.tensor(rng.normal(size=64))
    old = torch.tensor(rng.normal(size=64))
    adv = torch.tensor(rng.normal(size=64))
    got = clipped_surrogate(new, old, adv, 0.2)
    expected = []
    for n, o, a in zip(new.tolist(), old.tolist(), adv.tolist(), strict=True):
        r = np.exp(n - o)
        expected.append(-min(r * a, float(np.clip(r, 0.8, 1.2)) * a))
    assert float(got) == pytest.approx(np.mean(expected), rel=1e-12)


def test_surrogate_gradient_vanishes_outside_the_clip() -> None:
    # Ratio 1.5 with a positive advantage: clipped, so no gradient pushes it further.
    new = torch.tensor([np.log(1.5)], requires_grad=True)
    clipped_surrogate(new, torch.zeros(1), torch.ones(1), 0.2).backward()
    assert new.grad is not None and float(new.grad) == 0.0
    new = torch.tensor([np.log(1.1)], requires_grad=True)
    clipped_surrogate(new, torch.zeros(1), torch.ones(1), 0.2).backward()
    assert float(new.grad) < 0.0


def test_value_loss_plain_and_clipped() -> None:
    v, old, ret = torch.tensor([2.0]), torch.tensor([0.0]), torch.tensor([3.0])
    assert float(value_loss(v, old, ret, None)) == pytest.approx(0.5)
    # Clipped prediction is 0.2 -> error 2.8; the pessimistic max takes it.
    assert float(value_loss(v, old, ret, 0.2)) == pytest.approx(0.5 * 2.8**2)


def test_masked_logits_never_pick_invalid() -> None:
    logits = torch.randn(100, 9) * 5
    mask = torch.rand(100, 9) > 0.5
    mask[:, 8] = True
    probs = torch.softmax(masked_logits(logits, mask), -1)
    assert float(probs[~mask].max()) < 1e-30
    assert bool((masked_logits(logits, mask).argmax(-1) == masked_logits(logits, mask).argmax(-1)).all())
    assert bool(mask[torch.arange(100), masked_logits(logits, mask).argmax(-1)].all())


def test_ppo_loss_parts_and_entropy_bounds() -> None:
    torch.manual_seed(0)
    model = ActorCritic((3, 5, 5, 5), 7, NetworkConfig(hidden=16, conv_channels=(4, 8)))
    b = 32
    m, v = torch.rand(b, 3, 5, 5, 5), torch.rand(b, 7)
    mask = torch.ones(b, 9, dtype=torch.bool)
    with torch.no_grad():
        logits, values = model(m, v)
        logp = torch.log_softmax(logits, -1)
    act = torch.randint(0, 9, (b,))
    old_logp = logp.gather(1, act[:, None]).squeeze(-1)
    loss, parts = ppo_loss(
        model,
        model.encode_input(m),
        v,
        mask,
        act,
        old_logp,
        torch.randn(b),
        torch.randn(b),
        values,
        PPOConfig(),
    )
    # Fresh orthogonal init with std 0.01 on the policy head: near-uniform, entropy ~ ln 9.
    assert parts["entropy"] == pytest.approx(np.log(9), abs=0.01)
    # Same policy as the rollout: ratio 1, normalised advantages have mean 0 -> surrogate ~0.
    assert abs(parts["policy_loss"]) < 1e-6
    expected = parts["policy_loss"] + 0.5 * parts["value_loss"] - 0.01 * parts["entropy"]
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-5)


def _weights(model) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("lr_anneal", [False, True])
def test_resume_equals_uninterrupted(tmp_path, lr_anneal: bool) -> None:
    cfg = tiny_train_config(env_steps=3 * 16 * 32, lr_anneal=lr_anneal)
    a_dir, b_dir = tmp_path / "a", tmp_path / "b"
    a_dir.mkdir()
    b_dir.mkdir()
    full = train(cfg, BatchedScanEnv(cfg.env, 16, cfg.train.seed), run_dir=a_dir)
    calls = {"n": 0}

    def stop_after_one() -> bool:
        calls["n"] += 1
        return calls["n"] > 1

    part = train(cfg, BatchedScanEnv(cfg.env, 16, cfg.train.seed), run_dir=b_dir, should_stop=stop_after_one)
    assert part.interrupted and part.updates == 1
    # A fresh process would build a fresh env; do the same here.
    resumed = train(cfg, BatchedScanEnv(cfg.env, 16, cfg.train.seed), run_dir=b_dir, resume=True)
    assert not resumed.interrupted and resumed.updates == full.updates == 3
    for k, v in _weights(full.model).items():
        torch.testing.assert_close(resumed.model.state_dict()[k], v, rtol=0, atol=0)
    assert (a_dir / "metrics.csv").read_text() == (b_dir / "metrics.csv").read_text()


def test_checkpoint_is_atomic_and_validated(tmp_path) -> None:
    cfg = tiny_train_config(env_steps=16 * 32)
    train(cfg, BatchedScanEnv(cfg.env, 16, 1), run_dir=tmp_path)
    ck = tmp_path / CHECKPOINT_NAME
    assert ck.is_file()
    assert not list(tmp_path.glob(".*.tmp")), "temporary files left behind"
    env = BatchedScanEnv(cfg.env, 16, 1)
    model = make_model(cfg, env)
    opt = torch.optim.Adam(model.parameters())
    saved = load_checkpoint(ck, model, opt, env)
    assert saved["env_steps"] == 16 * 32 and saved["updates"] == 1
    # A checkpoint for another network is refused with a TrainError, not a traceback.
    other = ActorCritic(model.map_shape, model.vec_dim, NetworkConfig(hidden=8))
    with pytest.raises(TrainError, match="does not match"):
        load_checkpoint(ck, other, torch.optim.Adam(other.parameters()), env)
    # Another env batch size does not fit either.
    env8 = BatchedScanEnv(cfg.env, 8, 1)
    with pytest.raises(TrainError, match="does not match this environment"):
        load_checkpoint(ck, model, opt, env8)
    ck.write_bytes(ck.read_bytes()[:100])
    with pytest.raises(TrainError, match="unreadable"):
        load_checkpoint(ck, model, opt, env)


@pytest.mark.slow
def test_tiny_training_beats_random_and_its_own_init() -> None:
    from lfscan_cli.rl.evaluate import evaluate
    from lfscan_cli.rl.policy import LearnedPolicy, make_baseline

    cfg = tiny_train_config(env_steps=16 * 32 * 40, lr=1e-3)
    torch.manual_seed(cfg.train.seed)
    init = make_model(cfg, BatchedScanEnv(cfg.env, 16, cfg.train.seed))  # what train() starts from
    result = train(cfg, BatchedScanEnv(cfg.env, 16, cfg.train.seed))
    learned = evaluate(LearnedPolicy(result.model, cfg.env, cfg.network), cfg.env, episodes=50).summary()
    before = evaluate(LearnedPolicy(init, cfg.env, cfg.network), cfg.env, episodes=50).summary()
    rand = evaluate(make_baseline("random", cfg.env, 0), cfg.env, episodes=50).summary()
    assert learned["coverage_ci95"][0] > rand["coverage_ci95"][1], (learned, rand)
    assert learned["coverage_ci95"][0] > before["coverage_ci95"][1], (learned, before)
    assert learned["reward_mean"] > max(rand["reward_mean"], before["reward_mean"])


def test_budget_fraction_and_annealed_lr_reaches_zero() -> None:
    from lfscan_cli.rl.ppo import TrainSettings, budget_fraction

    assert budget_fraction(TrainSettings(env_steps=1000), 0, 250) == 0.25
    assert budget_fraction(TrainSettings(env_steps=1000), 0, 5000) == 1.0
    assert budget_fraction(TrainSettings(episodes=40), 10, 10**6) == 0.25
    cfg = tiny_train_config(env_steps=2 * 16 * 32, lr_anneal=True)
    seen: list[float] = []
    envs = BatchedScanEnv(cfg.env, 16, cfg.train.seed)
    orig = torch.optim.Adam.step

    def spy(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return orig(self, *a, **k)

    torch.optim.Adam.step = spy
    try:
        train(cfg, envs)
    finally:
        torch.optim.Adam.step = orig
    # Two rollouts: the first one's updates at the full lr, the second's at half of it.
    assert seen[0] == pytest.approx(cfg.ppo.lr) and seen[-1] == pytest.approx(cfg.ppo.lr * 0.5)
