"""The actor-critic's encoders: what the learned layers are given, and that every encoder trains."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfscan_cli.rl.network import ActorCritic, NetworkConfig


def _maps(b: int, w: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy((rng.random((b, 3, w, w, w)) < 0.3).astype(np.uint8))


def test_pool_encoder_input_is_block_fractions_and_the_exact_centre() -> None:
    w, k = 11, 5
    model = ActorCritic((3, w, w, w), 7, NetworkConfig(encoder="pool", center_vox=k, hidden=16))
    maps = _maps(4, w)
    enc = model.encode_input(maps).numpy()
    m = maps.numpy().astype(np.float64)
    blocks = (w - 3) // 2 + 1
    assert enc.shape == (4, 3 * blocks**3 + 3 * k**3)
    pooled = enc[:, : 3 * blocks**3].reshape(4, 3, blocks, blocks, blocks)
    for i, j, q in [(0, 0, 0), (2, 1, 4), (4, 4, 4)]:
        want = m[:, :, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3, 2 * q : 2 * q + 3].mean(axis=(2, 3, 4))
        np.testing.assert_allclose(pooled[:, :, i, j, q], want, rtol=1e-6)
    ref = torch.nn.functional.avg_pool3d(maps.float(), kernel_size=3, stride=2).flatten(1).numpy()
    np.testing.assert_array_equal(enc[:, : 3 * blocks**3], ref)
    lo = (w - k) // 2
    centre = enc[:, 3 * blocks**3 :].reshape(4, 3, k, k, k)
    np.testing.assert_array_equal(centre, m[:, :, lo : lo + k, lo : lo + k, lo : lo + k])


def test_pool_without_centre_and_bad_centre() -> None:
    model = ActorCritic((3, 9, 9, 9), 7, NetworkConfig(encoder="pool", hidden=16))
    assert model.encode_input(_maps(2, 9)).shape == (2, 3 * 4**3)
    with pytest.raises(ValueError, match="odd"):
        NetworkConfig(encoder="pool", center_vox=4)
    with pytest.raises(ValueError, match="exceeds"):
        ActorCritic((3, 5, 5, 5), 7, NetworkConfig(encoder="pool", center_vox=7))


@pytest.mark.parametrize("encoder", ["conv3d", "flat", "pool"])
def test_forward_equals_forward_encoded_and_gradients_reach_every_layer(encoder: str) -> None:
    torch.manual_seed(0)
    model = ActorCritic((3, 7, 7, 7), 5, NetworkConfig(encoder=encoder, center_vox=3, hidden=16))
    maps, vec = _maps(8, 7), torch.randn(8, 5)
    logits, value = model(maps, vec)
    logits2, value2 = model.forward_encoded(model.encode_input(maps), vec)
    torch.testing.assert_close(logits, logits2)
    torch.testing.assert_close(value, value2)
    assert logits.shape == (8, 9) and value.shape == (8,)
    (logits.pow(2).sum() + value.pow(2).sum()).backward()
    for name, p in model.named_parameters():
        if name.startswith("policy_head") or name.startswith("value_head"):
            continue
        assert p.grad is not None and p.grad.abs().sum() > 0, name
