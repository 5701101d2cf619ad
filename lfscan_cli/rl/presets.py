"""Named starting recipes for `lfscan train --preset NAME`: config tables applied before --config.

- `paper`: the paper's hyperparameters (discount 0.9, learning rate 1e-4, clip 0.2, depth 2) and
  lfscan's env defaults; the dataclass defaults, nothing changed. At the budgets a laptop affords it
  learns slowly (the model card measured it).
- `fast`: the recipe of the shipped policy (policies/default/train.toml): learning rate 1e-3
  annealed linearly to 0 over the budget, 1024 training worlds so a long run does not learn maps by
  heart, the paper's network and discount. A test keeps it equal to that file.
"""

from __future__ import annotations

from typing import Any

from lfscan_cli.errors import ConfigError

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "fast": {
        "env": {"world_pool_size": 1024, "world_seed": 0},
        "ppo": {"gamma": 0.9, "lr": 1e-3, "lr_anneal": True, "clip_coef": 0.2, "reward_scale": 0.1},
        "network": {
            "depth": 2,
            "hidden": 128,
            "encoder": "pool",
            "lookahead": True,
            "return_shield_steps": 0.0,
        },
        # Trained without the return shield, flown with it (what policies/default/policy.json says).
        "train": {"policy_return_shield_steps": 1.5},
    },
}
"""Preset name -> the tables it sets (the rest stays at the defaults)."""


def preset_tables(name: str) -> dict[str, dict[str, Any]]:
    """A copy of the preset's tables; ConfigError for an unknown name."""
    if name not in PRESETS:
        raise ConfigError(f"--preset must be one of {', '.join(PRESETS)}, got {name!r}")
    return {table: dict(values) for table, values in PRESETS[name].items()}


def merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`over`'s tables on top of `base`'s, key by key (a table in both keeps base's other keys)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = {**out[k], **v}
        else:
            out[k] = v
    return out
