"""Training checkpoints: one safetensors file of tensors plus JSON metadata, written atomically.

A checkpoint holds what an exact resume needs: the network weights, Adam's moments and step counts,
torch's global RNG state, the environment's arrays and numpy generator states, the observation the
next step acts on, and the run's counters. Nothing in it is pickled: tensors are safetensors, the
rest is JSON in the safetensors header, so reading a checkpoint never executes code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from lfscan_cli.atomic import atomic_write_bytes
from lfscan_cli.errors import TrainError

CHECKPOINT_NAME = "checkpoint.safetensors"
CHECKPOINT_VERSION = 1


def env_snapshot(env: Any) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The mutable state of a BatchedScanEnv: its per-pair arrays and scalar attributes.

    Taken from the object's attributes (every array with a leading axis of `num_envs` that owns its
    memory and is writable, plus scalars), so the env need not list them; read-only world pools and
    strided window views are skipped because they are rebuilt from the config.
    """
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    n = int(env.num_envs)
    for name, val in vars(env).items():
        if isinstance(val, np.ndarray):
            # Raw-byte (void) arrays are scratch space of the window builder, never state.
            owned = val.base is None and val.flags.writeable and val.dtype.kind != "V"
            if val.ndim >= 1 and val.shape[0] == n and owned:
                arrays[name] = val
        elif isinstance(val, bool | int | float | str) and not isinstance(val, np.ndarray):
            meta[name] = {"scalar": val}
    return arrays, meta


def restore_env(env: Any, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write a snapshot back into `env` in place (views such as `env.state` stay valid)."""
    current, _ = env_snapshot(env)
    if set(current) != set(arrays):
        diff = sorted(set(current) ^ set(arrays))
        raise TrainError(f"checkpoint does not match this environment (arrays {', '.join(diff[:3])})")
    for key, saved in arrays.items():
        target = current[key]
        if target.shape != saved.shape:
            raise TrainError(
                f"checkpoint does not match this environment ({key} has shape {saved.shape}, env {target.shape})"
            )
        target[...] = saved
    for key, m in meta.items():
        setattr(env, key, m["scalar"])


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    env: Any,
    obs: dict[str, np.ndarray],
    counters: dict[str, Any],
) -> Path:
    """Write the checkpoint atomically (a crash leaves the previous one intact)."""
    tensors: dict[str, torch.Tensor] = {}
    for k, v in model.state_dict().items():
        tensors[f"model.{k}"] = v.detach().clone().contiguous()
    opt_state = optimizer.state_dict()
    params_meta: dict[str, list[str]] = {}
    for pid, st in opt_state["state"].items():
        params_meta[str(pid)] = []
        for k, v in st.items():
            tensors[f"optim.{pid}.{k}"] = torch.as_tensor(v).detach().clone().contiguous()
            params_meta[str(pid)].append(k)
    tensors["rng.torch"] = torch.get_rng_state().clone()
    arrays, env_meta = env_snapshot(env)
    for k, a in arrays.items():
        tensors[f"env.{k}"] = torch.from_numpy(np.ascontiguousarray(a).copy())
    for k, a in obs.items():
        tensors[f"obs.{k}"] = torch.from_numpy(np.ascontiguousarray(a).copy())
    meta = {
        "version": CHECKPOINT_VERSION,
        "counters": counters,
        "optim_param_groups": opt_state["param_groups"],
        "optim_state_keys": params_meta,
        "env_meta": env_meta,
        "env_dtypes": {k: str(a.dtype) for k, a in arrays.items()},
    }
    data = st_save(tensors, metadata={"lfscan": json.dumps(meta)})
    return atomic_write_bytes(path, data)


def load_checkpoint(
    path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, env: Any
) -> dict[str, Any]:
    """Restore model, optimizer, RNG and env from `path`; returns the counters and the observation."""
    if not path.exists():
        raise TrainError(f"no checkpoint to resume from: {path}")
    try:
        raw = path.read_bytes()
        tensors = st_load(raw)
        header_len = int.from_bytes(raw[:8], "little")
        header = json.loads(raw[8 : 8 + header_len])
        meta = json.loads(header["__metadata__"]["lfscan"])
    except (SafetensorError, OSError, ValueError, KeyError) as e:
        raise TrainError(f"checkpoint {path} is unreadable: {e}") from None
    if meta.get("version") != CHECKPOINT_VERSION:
        raise TrainError(
            f"checkpoint {path} has version {meta.get('version')}, expected {CHECKPOINT_VERSION}"
        )
    model_sd = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    try:
        model.load_state_dict(model_sd, strict=True)
    except RuntimeError as e:
        raise TrainError(f"checkpoint {path} does not match the configured network: {str(e)[:200]}") from None
    state: dict[int, dict[str, torch.Tensor]] = {}
    for pid, keys in meta["optim_state_keys"].items():
        state[int(pid)] = {k: tensors[f"optim.{pid}.{k}"] for k in keys}
    optimizer.load_state_dict({"state": state, "param_groups": meta["optim_param_groups"]})
    torch.set_rng_state(tensors["rng.torch"])
    arrays = {
        k[4:]: v.numpy().astype(meta["env_dtypes"][k[4:]], copy=False)
        for k, v in tensors.items()
        if k.startswith("env.")
    }
    restore_env(env, arrays, meta["env_meta"])
    obs = {k[4:]: v.numpy() for k, v in tensors.items() if k.startswith("obs.")}
    live = getattr(env, "obs", None)
    if isinstance(live, dict) and set(live) == set(obs):
        # The env's observation buffers are state too (a pair whose window did not move keeps it),
        # so they get the saved observation back and stay the arrays the trainer reads.
        for k, v in obs.items():
            if live[k].shape != v.shape:
                raise TrainError(f"checkpoint {path} does not match this environment (obs {k} shape)")
            live[k][...] = v
        obs = live
    out = dict(meta["counters"])
    out["obs"] = obs
    return out
