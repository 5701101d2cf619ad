"""The policy interface shared by the learned policy, the baselines, evaluation and the flight code.

A policy folder holds `policy.safetensors` (the network weights, nothing executable) and
`policy.json`: format version, the EnvConfig it was trained with, the NetworkConfig, the observation
shapes and a free-form `trained` record (command, budget, time). `load_policy` checks every piece and
raises PolicyError with one line when a file is missing, corrupt or does not fit its config.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from lfscan_cli.atomic import atomic_write_bytes, atomic_write_json
from lfscan_cli.config import from_dict, to_dict
from lfscan_cli.env import EnvConfig, valid_action_mask
from lfscan_cli.env.actions import NUM_ACTIONS
from lfscan_cli.env.state import ScanState
from lfscan_cli.errors import ConfigError, PolicyError
from lfscan_cli.rl.features import extra_vec_size, policy_vec, return_shield
from lfscan_cli.rl.network import ActorCritic, NetworkConfig, masked_logits

POLICY_FORMAT_VERSION = 1
WEIGHTS_NAME = "policy.safetensors"
META_NAME = "policy.json"
MAX_META_BYTES = 1 << 20
"""Largest policy.json (and safetensors header) read; a real one is about 3 kB."""


@runtime_checkable
class Policy(Protocol):
    """Chooses one action per pair from the observation and the scan state."""

    name: str

    def act(self, obs: dict[str, np.ndarray], state: ScanState) -> np.ndarray:
        """(N,) int64 actions in 0..8 for the N pairs of `state`."""
        ...

    def reset(self, done_mask: np.ndarray) -> None:
        """Forget per-episode memory of the pairs where `done_mask` (N,) is True."""
        ...


class LearnedPolicy:
    """A trained actor-critic: at evaluation the argmax of the logits over the valid actions."""

    def __init__(
        self,
        model: ActorCritic,
        env_config: EnvConfig,
        network_config: NetworkConfig,
        *,
        name: str = "learned",
        deterministic: bool = True,
        seed: int = 0,
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.model = model.eval()
        self.env_config = env_config
        self.network_config = network_config
        self.name = name
        self.deterministic = deterministic
        self.meta = meta or {}
        self._gen = torch.Generator().manual_seed(seed)

    def act(self, obs: dict[str, np.ndarray], state: ScanState) -> np.ndarray:
        nc = self.network_config
        mask_np = valid_action_mask(state, self.env_config)
        mask = torch.from_numpy(return_shield(mask_np, state, self.env_config, nc.return_shield_steps))
        vec = policy_vec(
            obs["vec"], state, self.env_config, nc.lookahead, nc.battery_steps, None, nc.unmeasured_pull
        )
        with torch.no_grad():
            logits, _ = self.model(self._map_input(obs["map"]), torch.from_numpy(vec))
            logits = masked_logits(logits, mask)
            if self.deterministic:
                a = logits.argmax(dim=-1)
            else:
                a = torch.multinomial(torch.softmax(logits, -1), 1, generator=self._gen).squeeze(-1)
        return a.numpy().astype(np.int64)

    def reset(self, done_mask: np.ndarray) -> None:
        """The learned policy keeps no memory between steps."""

    def _map_input(self, map_obs: np.ndarray) -> torch.Tensor:
        """The map channels the network reads: a one-pair policy (3 channels) flying in a swarm env
        sees its first three (other pairs reach it as obstacles in the action mask); a K-pair policy
        (4) given a one-pair observation gets an empty other-pairs channel (there are none)."""
        m = torch.from_numpy(np.asarray(map_obs)).float()
        c = self.model.map_shape[0]
        if m.shape[1] > c:
            return m[:, :c]
        if m.shape[1] < c:
            pad = torch.zeros((m.shape[0], c - m.shape[1], *m.shape[2:]), dtype=m.dtype)
            return torch.cat([m, pad], dim=1)
        return m


def save_policy(
    folder: Path,
    model: ActorCritic,
    env_config: EnvConfig,
    network_config: NetworkConfig,
    trained: dict[str, Any] | None = None,
) -> Path:
    """Write a policy folder (weights first, then the JSON that makes it complete)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    tmp = folder / f".{WEIGHTS_NAME}.tmp"
    save_file(tensors, str(tmp))
    atomic_write_bytes(folder / WEIGHTS_NAME, tmp.read_bytes())
    tmp.unlink()
    meta = {
        "format_version": POLICY_FORMAT_VERSION,
        "kind": "lfscan-actor-critic",
        "num_actions": NUM_ACTIONS,
        "obs_shapes": {"map": list(model.map_shape), "vec": [model.vec_dim]},
        "env_config": to_dict(env_config),
        "network_config": to_dict(network_config),
        "trained": trained or {},
    }
    atomic_write_json(folder / META_NAME, meta)
    return folder


def load_policy(path: str | Path, *, deterministic: bool = True, seed: int = 0) -> LearnedPolicy:
    """Load and validate a policy folder (or its policy.json / policy.safetensors)."""
    given = Path(path)
    folder = given
    if given.is_file():
        if given.name not in (META_NAME, WEIGHTS_NAME):
            hint = f" (to fly a fixed world, give it as --world {given})" if given.suffix == ".npz" else ""
            raise PolicyError(f"{given} is a file, not a policy folder{hint}")
        folder = given.parent
    if not folder.exists():
        hint = f" (a world file goes to --world {given})" if given.suffix == ".npz" else ""
        raise PolicyError(f"policy folder not found: {given}{hint}")
    if not folder.is_dir():
        raise PolicyError(f"{given} is not a policy folder")
    meta_path, weights_path = folder / META_NAME, folder / WEIGHTS_NAME
    for p in (meta_path, weights_path):
        if not p.is_file():
            raise PolicyError(f"{folder} is not a policy folder: {p.name} is missing")
    try:
        if meta_path.stat().st_size > MAX_META_BYTES:
            raise PolicyError(f"{meta_path} is larger than {MAX_META_BYTES:,} bytes; it is not a policy.json")
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PolicyError(f"{meta_path} is not valid JSON: {e}") from None
    except RecursionError:
        raise PolicyError(f"{meta_path} nests too deeply to be a policy.json") from None
    except OSError as e:
        raise PolicyError(f"cannot read {meta_path}: {e.strerror}") from None
    if not isinstance(meta, dict):
        raise PolicyError(f"{meta_path} must hold a JSON object")
    if meta.get("format_version") != POLICY_FORMAT_VERSION:
        raise PolicyError(
            f"{meta_path}: format_version {meta.get('format_version')!r} is not supported "
            f"(this lfscan reads {POLICY_FORMAT_VERSION})"
        )
    try:
        env_config = from_dict(EnvConfig, meta["env_config"], where="policy.env_config")
        net_config = from_dict(NetworkConfig, meta["network_config"], where="policy.network_config")
        map_shape = tuple(int(s) for s in meta["obs_shapes"]["map"])
        vec_dim = int(meta["obs_shapes"]["vec"][0])
    except KeyError as e:
        raise PolicyError(f"{meta_path} lacks the field {e}") from None
    except (ConfigError, TypeError, ValueError, IndexError, OverflowError) as e:
        raise PolicyError(f"{meta_path} has an invalid config: {e}") from None
    expected = expected_obs_shapes(env_config)
    expected_vec = expected["vec"][0] + extra_vec_size(
        net_config.lookahead, net_config.battery_steps, net_config.unmeasured_pull
    )
    if (map_shape, vec_dim) != (expected["map"], expected_vec):
        raise PolicyError(
            f"{meta_path}: observation shapes map {map_shape} vec {vec_dim} do not match its env config "
            f"and network config (map {expected['map']} vec {expected_vec})"
        )
    # The network is built from a config whose sizes are capped (NetworkConfig's ranges), and the
    # weights file may not be larger than that network: nothing big is allocated from a small file.
    try:
        model = ActorCritic(map_shape, vec_dim, net_config)
    except (ValueError, RuntimeError) as e:
        raise PolicyError(f"{meta_path}: cannot build the network: {e}") from None
    want = model.state_dict()
    want_bytes = sum(v.numel() * v.element_size() for v in want.values())
    if weights_path.stat().st_size > want_bytes + MAX_META_BYTES:
        raise PolicyError(
            f"{weights_path} holds {weights_path.stat().st_size:,} bytes, more than its network config needs "
            f"({want_bytes:,} bytes of weights)"
        )
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as e:
        raise PolicyError(f"{weights_path} is not a readable safetensors file: {e}") from None
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    if missing or extra:
        raise PolicyError(
            f"{weights_path} does not match its network config "
            f"(missing {', '.join(missing[:3]) or 'none'}; unexpected {', '.join(extra[:3]) or 'none'})"
        )
    for k, v in want.items():
        if tensors[k].dtype != v.dtype:
            raise PolicyError(
                f"{weights_path}: tensor {k} is {str(tensors[k].dtype).removeprefix('torch.')}, "
                f"the network needs {str(v.dtype).removeprefix('torch.')}"
            )
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise PolicyError(
                f"{weights_path}: tensor {k} has shape {tuple(tensors[k].shape)}, "
                f"the network config needs {tuple(v.shape)}"
            )
        if not torch.isfinite(tensors[k]).all():
            raise PolicyError(f"{weights_path}: tensor {k} holds NaN or infinite values")
    model.load_state_dict(tensors, strict=True)
    return LearnedPolicy(
        model,
        env_config,
        net_config,
        name=str(meta.get("name", folder.name)),
        deterministic=deterministic,
        seed=seed,
        meta=meta,
    )


def expected_obs_shapes(env_config: EnvConfig) -> dict[str, tuple[int, ...]]:
    """Per-pair observation shapes a policy of `env_config` reads (before policy-side features): the
    three single-pair map channels, plus the other pairs' UAVs when it was trained with several."""
    from lfscan_cli.env import vec_size
    from lfscan_cli.rl.ppo import policy_map_channels

    w = env_config.window_vox
    return {"map": (policy_map_channels(env_config), w, w, w), "vec": (vec_size(env_config),)}


def make_baseline(name: str, env_config: EnvConfig, seed: int = 0) -> Policy:
    """A rule-based policy by name: random, lawnmower or greedy."""
    from lfscan_cli.rl.baselines import make_baseline as _make

    return _make(name, env_config, seed)
