"""Training checkpoints: one safetensors file of tensors plus JSON metadata, written atomically.

A checkpoint holds what an exact resume needs: the network weights, Adam's moments and step counts,
torch's global RNG state, the environment's `snapshot()` (its state arrays and observation buffers)
and the run's counters. Nothing in it is pickled: tensors are safetensors, the rest is JSON in the
safetensors header, so reading a checkpoint never executes code. A damaged or tampered checkpoint
is a TrainError with one line that names what is wrong, never a KeyError from deep inside.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from lfscan_cli.atomic import atomic_write_bytes
from lfscan_cli.errors import EnvError, TrainError

CHECKPOINT_NAME = "checkpoint.safetensors"
CHECKPOINT_VERSION = 2
"""2: the env is saved through BatchedScanEnv.snapshot() (1 scanned the env's attributes)."""

_COUNTERS = {
    "episodes": int,
    "env_steps": int,
    "updates": int,
    "wall_s": float,
    "recent_reward": list,
    "recent_coverage": list,
}


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    env: Any,
    counters: dict[str, Any],
) -> Path:
    """Write the checkpoint atomically (a crash, or a full disk, leaves the previous one intact)."""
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
    snap = env.snapshot()
    env_scalars = {k: v for k, v in snap.items() if not isinstance(v, np.ndarray)}
    env_arrays = {k: v for k, v in snap.items() if isinstance(v, np.ndarray)}
    for k, a in env_arrays.items():
        # safetensors has no uint64: such arrays travel as int64 bytes, their dtype in the header.
        raw = a.view(np.int64) if a.dtype == np.uint64 else a
        tensors[f"env.{k}"] = torch.from_numpy(np.ascontiguousarray(raw).copy())
    meta = {
        "version": CHECKPOINT_VERSION,
        "counters": counters,
        "optim_param_groups": opt_state["param_groups"],
        "optim_state_keys": params_meta,
        "env_scalars": env_scalars,
        "env_dtypes": {k: str(a.dtype) for k, a in env_arrays.items()},
    }
    data = st_save(tensors, metadata={"lfscan": json.dumps(meta)})
    return atomic_write_bytes(path, data)


def load_checkpoint(
    path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, env: Any
) -> dict[str, Any]:
    """Restore model, optimizer, RNG and env from `path`; returns the run's counters.

    Everything is checked before anything is changed, so a bad checkpoint leaves model, optimizer
    and env as they were.
    """
    if not path.exists():
        raise TrainError(f"no checkpoint to resume from: {path}")
    where = f"checkpoint {path}"
    try:
        raw = path.read_bytes()
        tensors = st_load(raw)
        header_len = int.from_bytes(raw[:8], "little")
        header = json.loads(raw[8 : 8 + header_len])
        meta = json.loads(header["__metadata__"]["lfscan"])
    except (SafetensorError, OSError, ValueError, KeyError, TypeError, RecursionError) as e:
        raise TrainError(f"{where} is unreadable: {_short(e)}") from None
    if not isinstance(meta, dict):
        raise TrainError(f"{where}: its lfscan metadata is not a JSON object")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise TrainError(
            f"{where} has version {meta.get('version')!r}, this lfscan resumes version {CHECKPOINT_VERSION} "
            "(start a new run, or resume with the lfscan that wrote it)"
        )
    counters = _counters(meta.get("counters"), where)
    model_sd = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    _check_model(model, model_sd, where)
    opt_sd = _optimizer_state(meta, tensors, optimizer, where)
    rng = tensors.get("rng.torch")
    if rng is None or rng.dtype != torch.uint8 or rng.shape != torch.get_rng_state().shape:
        raise TrainError(f"{where}: rng.torch is missing or not a torch RNG state")
    snap = _env_snapshot(meta, tensors, where)

    model.load_state_dict(model_sd, strict=True)
    try:
        env.restore(snap)
    except EnvError as e:
        raise TrainError(f"{where} does not match this environment: {e}") from None
    try:
        optimizer.load_state_dict(opt_sd)
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise TrainError(f"{where}: the optimizer state does not fit the network: {_short(e)}") from None
    torch.set_rng_state(rng)
    return counters


def _short(e: BaseException) -> str:
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    return text[:200]


def _counters(raw: Any, where: str) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise TrainError(f"{where}: its counters are missing")
    out: dict[str, Any] = {}
    for name, kind in _COUNTERS.items():
        v = raw.get(name)
        if kind is int and not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            raise TrainError(f"{where}: counter {name} must be a non-negative integer, got {v!r}")
        if kind is float and not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise TrainError(f"{where}: counter {name} must be a non-negative number, got {v!r}")
        if kind is list and not (isinstance(v, list) and all(isinstance(x, int | float) for x in v)):
            raise TrainError(f"{where}: counter {name} must be a list of numbers")
        out[name] = v
    return out


def _check_model(model: torch.nn.Module, saved: dict[str, torch.Tensor], where: str) -> None:
    want = model.state_dict()
    missing, extra = sorted(set(want) - set(saved)), sorted(set(saved) - set(want))
    if missing or extra:
        raise TrainError(
            f"{where} does not match the configured network "
            f"(missing {', '.join(missing[:3]) or 'none'}; unexpected {', '.join(extra[:3]) or 'none'})"
        )
    for k, v in want.items():
        s = saved[k]
        if s.shape != v.shape or s.dtype != v.dtype:
            raise TrainError(
                f"{where} does not match the configured network: tensor {k} is {s.dtype} {tuple(s.shape)}, "
                f"the network needs {v.dtype} {tuple(v.shape)}"
            )
        if not torch.isfinite(s).all():
            raise TrainError(f"{where}: model tensor {k} holds NaN or infinite values")


def _optimizer_state(
    meta: dict[str, Any], tensors: dict[str, torch.Tensor], optimizer: torch.optim.Optimizer, where: str
) -> dict[str, Any]:
    keys, groups = meta.get("optim_state_keys"), meta.get("optim_param_groups")
    if not isinstance(keys, dict) or not isinstance(groups, list):
        raise TrainError(f"{where}: the optimizer state is missing")
    current = optimizer.state_dict()["param_groups"]
    if len(groups) != len(current) or not all(isinstance(g, dict) for g in groups):
        raise TrainError(
            f"{where}: the optimizer state has {len(groups)} parameter groups, expected {len(current)}"
        )
    for g, c in zip(groups, current, strict=True):
        if sorted(g) != sorted(c) or g.get("params") != c["params"]:
            raise TrainError(f"{where}: the optimizer's parameter groups do not fit this network")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    state: dict[int, dict[str, torch.Tensor]] = {}
    known = set()
    for pid, names in keys.items():
        try:
            i = int(pid)
        except (TypeError, ValueError):
            raise TrainError(f"{where}: optimizer state id {pid!r} is not a number") from None
        if not 0 <= i < len(params) or not isinstance(names, list):
            raise TrainError(f"{where}: optimizer state id {pid} does not fit this network")
        entry: dict[str, torch.Tensor] = {}
        for name in names:
            key = f"optim.{pid}.{name}"
            known.add(key)
            t = tensors.get(key)
            if t is None:
                raise TrainError(f"{where}: tensor {key} is missing")
            if name in ("exp_avg", "exp_avg_sq") and t.shape != params[i].shape:
                raise TrainError(
                    f"{where}: tensor {key} has shape {tuple(t.shape)}, expected {tuple(params[i].shape)}"
                )
            entry[name] = t
        state[i] = entry
    stray = sorted(k for k in tensors if k.startswith("optim.") and k not in known)
    if stray:
        raise TrainError(f"{where}: unexpected tensor {stray[0]}")
    return {"state": state, "param_groups": groups}


def _env_snapshot(meta: dict[str, Any], tensors: dict[str, torch.Tensor], where: str) -> dict[str, Any]:
    dtypes, scalars = meta.get("env_dtypes"), meta.get("env_scalars")
    if not isinstance(dtypes, dict) or not isinstance(scalars, dict):
        raise TrainError(f"{where}: the environment state (env_dtypes, env_scalars) is missing")
    snap: dict[str, Any] = dict(scalars)
    names = {k[4:] for k in tensors if k.startswith("env.")}
    if names != set(dtypes):
        odd = sorted(names ^ set(dtypes))
        raise TrainError(f"{where}: environment arrays and their dtypes disagree ({', '.join(odd[:3])})")
    for name, dt in dtypes.items():
        try:
            dtype = np.dtype(dt)
        except TypeError:
            raise TrainError(f"{where}: env array {name} has an unknown dtype {dt!r}") from None
        a = tensors[f"env.{name}"].numpy()
        if dtype == np.uint64 and a.dtype == np.int64:
            a = a.view(np.uint64)
        if a.dtype != dtype:
            raise TrainError(f"{where}: env array {name} is {a.dtype}, its header says {dtype}")
        snap[name] = a
    return snap
