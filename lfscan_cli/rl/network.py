"""The actor-critic network: a small 3D convolution encoder over the voxel window plus an MLP.

Input is the environment's observation dict: `map` (B, C, W, W, W) float (channels such as obstacle,
measured, follower around the leader) and `vec` (B, F) float (batteries, bearing, distance home, ...).
The map goes through two 3x3x3 convolutions of stride 2 (each halves the window, 9 -> 5 -> 3),
is flattened and joined with `vec`; `depth` fully connected hidden layers follow (the paper's
"depth"), then a policy head (logits over the nine actions) and a value head.

Why this shape (measured on one CPU thread, 4 x 9^3 window, minibatch 256, forward + backward +
Adam): stride-1 then stride-2 convolutions took 110 ms, stride 2 twice 22 ms, a 2D convolution with
altitude as channels 25-30 ms, a flat MLP 7.5 ms. Stride 2 twice keeps the 3D weight sharing (small
policy files, obstacle shapes recognised anywhere in the window) at a cost the PPO update can afford;
`encoder = "flat"` is the fast alternative. On the shipped 3 x 11^3 window, per training sample:
channels (16, 32) 147 us, (8, 16) 89 us (the default), flat 50 us.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from lfscan_cli.env.actions import NUM_ACTIONS


@dataclass
class NetworkConfig:
    """Actor-critic architecture."""

    depth: int = 2
    """Fully connected hidden layers after the map encoder (the paper's network depth)."""
    hidden: int = 128
    """Width of each hidden layer."""
    encoder: Literal["conv3d", "flat", "pool"] = "conv3d"
    """Map encoder: two 3D convolutions, the flattened window straight into the MLP, or the window
    average-pooled (3 x 3 x 3 blocks, stride 2: the fraction of each block that is obstacle /
    measured / follower) into the MLP."""
    conv_channels: tuple[int, int] = (8, 16)
    """Output channels of the two 3D convolutions."""
    lookahead: bool = True
    """Append the per-action one-step new-voxel counts to `vec` (see rl/features.py)."""
    battery_steps: bool = False
    """Append the battery margin in steps of worst-case cost per UAV to `vec` (see rl/features.py)."""
    return_shield_steps: float = 1.5
    """Policy rule, not a layer: only RETURN is allowed once a battery margin is down to this many
    worst-case steps (0 = off); applied in training and at evaluation (see rl/features.py)."""

    def __post_init__(self) -> None:
        if self.depth < 1:
            raise ValueError("network depth must be >= 1")
        if self.hidden < 1:
            raise ValueError("network hidden width must be >= 1")


POOL_KERNEL_VOX = 3
"""Edge of the blocks the `pool` encoder averages (voxels)."""
POOL_STRIDE_VOX = 2
"""Step between those blocks (voxels): an 11^3 window becomes 5^3 overlapping blocks."""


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
            self.encoder = nn.Flatten()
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
        x = map_obs.float()
        if self.config.encoder == "pool":
            with torch.no_grad():
                x = nn.functional.avg_pool3d(x, kernel_size=POOL_KERNEL_VOX, stride=POOL_STRIDE_VOX)
        return x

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
