"""The actor-critic network: an encoder for the 3D voxel window plus an MLP.

Input is the environment's observation dict: `map` (B, C, W, W, W) (channels obstacle, measured,
follower around the leader; uint8 or float) and `vec` (B, F) float (batteries, bearing, distance
home, coarse map, ... plus the policy's lookahead features). The encoder turns the map into a flat
vector that is joined with `vec`; `depth` fully connected hidden layers follow (the paper's
"depth"), then a policy head (logits over the nine actions) and a value head.

Encoders (`NetworkConfig.encoder`):
- `pool` (the default and the shipped policy's): the fraction of each 3 x 3 x 3 block (stride 2,
  so 11^3 -> 5^3 overlapping blocks) that is obstacle / measured / follower, straight into the MLP;
  `center_vox` adds the exact cube around the leader. The pooling has no weights, so PPO computes it
  once per sample in the rollout (`encode_input`) and the update epochs train the MLP alone.
- `conv3d`: two 3x3x3 convolutions of stride 2 (8 and 16 channels, 11^3 -> 6^3 -> 3^3).
- `flat`: the whole window flattened into the first hidden layer.

Why `pool` (measured on this 2-core machine, one torch thread; forward + backward + Adam of a
512-sample minibatch, and the shipped config's training on 100 held-out worlds): conv3d 29-32 ms
per minibatch (oneDNN's stride-2 backward is most of it; channels-last and im2col variants were no
faster), flat 16 ms, pool 3.4 ms. `lfscan train` then runs at 9-11k env steps/s with pool against
1.7-2.6k with conv3d. The conv3d policy (2M env steps, 20 min) evaluated at coverage 0.0886 [0.0878,
0.0895]; the shipped pool policy (6M env steps, 9.4 min, lr annealed) at 0.0898 [0.0891, 0.0904];
greedy 0.0782. The exact centre cube did not help (0.0861 vs 0.0858 at 3M env steps); the model
card in policies/default lists the variants tried.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch
from torch import nn

from lfscan_cli.config import check, invalid, setting
from lfscan_cli.env.actions import NUM_ACTIONS

MAX_DEPTH = 16
"""Most hidden layers a network may have (checked before anything is allocated)."""
MAX_HIDDEN = 4096
"""Widest hidden layer (4096^2 weights = 64 MB per layer)."""


@dataclass
class NetworkConfig:
    """Actor-critic architecture."""

    TABLE: ClassVar[str] = "network"

    depth: int = setting(2, ge=1, le=MAX_DEPTH)
    """Fully connected hidden layers after the map encoder (the paper's network depth)."""
    hidden: int = setting(128, ge=1, le=MAX_HIDDEN)
    """Width of each hidden layer."""
    encoder: Literal["conv3d", "flat", "pool"] = "pool"
    """Map encoder: two 3D convolutions, the flattened window straight into the MLP, or the window
    average-pooled (3 x 3 x 3 blocks, stride 2: the fraction of each block that is obstacle /
    measured / follower) into the MLP."""
    center_vox: int = setting(0, ge=0, le=31)
    """`pool` encoder only: edge of the cube around the leader also given at full resolution (odd,
    0 = none), so the nearest obstacles and measured voxels are seen exactly."""
    conv_channels: tuple[int, int] = setting((8, 16), ge=1, le=256)
    """Output channels of the two 3D convolutions."""
    lookahead: bool = True
    """Append the per-action one-step new-voxel counts to `vec` (see rl/features.py)."""
    battery_steps: bool = False
    """Append the battery margin in steps of worst-case cost per UAV to `vec` (see rl/features.py)."""
    unmeasured_pull: bool = False
    """Append the pull of the unmeasured volume per move (from the coarse global map; see
    rl/features.py): which way the free volume not yet measured lies, for later sorties."""
    return_shield_steps: float = setting(1.5, ge=0.0, le=1000.0)
    """Policy rule, not a layer: only RETURN is allowed once a battery margin is down to this many
    worst-case steps (0 = off); applied in training and at evaluation (see rl/features.py)."""

    def __post_init__(self) -> None:
        check(self)
        if self.center_vox and self.center_vox % 2 == 0:
            raise invalid(self, "center_vox", f"must be 0 or a positive odd number, got {self.center_vox}")


POOL_KERNEL_VOX = 3
"""Edge of the blocks the `pool` encoder averages (voxels)."""
POOL_STRIDE_VOX = 2
"""Step between those blocks (voxels): an 11^3 window becomes 5^3 overlapping blocks."""


def _block_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean of each POOL_KERNEL_VOX^3 block at stride POOL_STRIDE_VOX over the last three axes.

    The same numbers as `avg_pool3d` (tested), as separable sums of strided slices of the integer
    map, then one division: no float copy of the whole window is made (about as fast as avg_pool3d
    on a rollout batch of 32 windows).
    """
    k, s = POOL_KERNEL_VOX, POOL_STRIDE_VOX
    acc = x if x.dtype.is_floating_point else x.to(torch.int32 if k**3 > 255 else torch.uint8)
    for dim in (2, 3, 4):
        n = (acc.shape[dim] - k) // s + 1
        total = acc.narrow(dim, 0, (n - 1) * s + 1)[_strided(dim, s)]
        for o in range(1, k):
            total = total + acc.narrow(dim, o, (n - 1) * s + 1)[_strided(dim, s)]
        acc = total
    return acc.float() / float(k**3)


def _strided(dim: int, step: int) -> tuple[slice, ...]:
    return (slice(None),) * dim + (slice(None, None, step),)


def _layer_init(layer: nn.Module, std: float = float(np.sqrt(2)), bias: float = 0.0) -> nn.Module:
    # Orthogonal init as in CleanRL/SB3 PPO: keeps early logits small and training stable.
    if isinstance(layer, nn.Linear | nn.Conv3d):
        nn.init.orthogonal_(layer.weight, std)
        nn.init.constant_(layer.bias, bias)
    return layer


class ActorCritic(nn.Module):
    """Shared encoder and trunk; separate policy and value heads."""

    def __init__(self, map_shape: tuple[int, ...], vec_dim: int, config: NetworkConfig) -> None:
        super().__init__()
        self.map_shape = tuple(int(s) for s in map_shape)
        self.vec_dim = int(vec_dim)
        self.config = config
        c = self.map_shape[0]
        if config.encoder == "conv3d":
            c1, c2 = config.conv_channels
            self.encoder: nn.Module = nn.Sequential(
                _layer_init(nn.Conv3d(c, c1, kernel_size=3, stride=2, padding=1)),
                nn.ReLU(),
                _layer_init(nn.Conv3d(c1, c2, kernel_size=3, stride=2, padding=1)),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                enc_dim = int(self.encoder(torch.zeros((1, *self.map_shape))).shape[1])
        elif config.encoder == "pool":
            if config.center_vox > min(self.map_shape[1:]):
                raise ValueError(
                    f"network center_vox {config.center_vox} exceeds the window {self.map_shape[1]}"
                )
            self.encoder = nn.Identity()
            enc_dim = int(np.prod(self.encode_input(torch.zeros((1, *self.map_shape))).shape[1:]))
        else:
            self.encoder = nn.Flatten()
            enc_dim = int(np.prod(self.map_shape))
        layers: list[nn.Module] = []
        width = enc_dim + self.vec_dim
        for _ in range(config.depth):
            layers += [_layer_init(nn.Linear(width, config.hidden)), nn.ReLU()]
            width = config.hidden
        self.trunk = nn.Sequential(*layers)
        self.policy_head = _layer_init(nn.Linear(width, NUM_ACTIONS), std=0.01)
        self.value_head = _layer_init(nn.Linear(width, 1), std=1.0)

    def encode_input(self, map_obs: torch.Tensor) -> torch.Tensor:
        """The weight-free part of the encoder: `map` (B, C, W, W, W) any dtype -> float32 input of the
        learned layers. PPO computes it once per sample in the rollout, not once per update epoch."""
        if self.config.encoder != "pool":
            return map_obs.float()
        with torch.no_grad():
            pooled = _block_mean(map_obs).flatten(1)
            k = self.config.center_vox
            if not k:
                return pooled
            lo = (self.map_shape[1] - k) // 2
            centre = map_obs[:, :, lo : lo + k, lo : lo + k, lo : lo + k].float()
            return torch.cat([pooled, centre.flatten(1)], dim=1)

    def features_encoded(self, enc_in: torch.Tensor, vec_obs: torch.Tensor) -> torch.Tensor:
        """Last hidden layer (B, hidden) from `encode_input(map)` and `vec`."""
        return self.trunk(torch.cat([self.encoder(enc_in), vec_obs], dim=1))

    def features(self, map_obs: torch.Tensor, vec_obs: torch.Tensor) -> torch.Tensor:
        return self.features_encoded(self.encode_input(map_obs), vec_obs)

    def forward_encoded(
        self, enc_in: torch.Tensor, vec_obs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits (B, 9) and values (B,) from `encode_input(map)` and `vec`."""
        h = self.features_encoded(enc_in, vec_obs)
        return self.policy_head(h), self.value_head(h).squeeze(-1)

    def forward(self, map_obs: torch.Tensor, vec_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits (B, 9) and values (B,)."""
        return self.forward_encoded(self.encode_input(map_obs), vec_obs)


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Logits with invalid actions (mask False) pushed to a large negative value."""
    return torch.where(mask, logits, torch.full_like(logits, -1e9))
