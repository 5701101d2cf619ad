"""Policy-side input features computed from the ScanState, appended to the env's `vec` observation.

`lookahead`: for each of the nine actions, the voxels the beam would newly measure after it,
divided by the beam length (spacing + 1 voxels), and -1 where the action is blocked (the same one-
step count the greedy baseline maximises; RETURN is 0). The window shows the measured voxels only
around the leader; this tells the network directly what each move would gain, so it can spend its
capacity on what the greedy rule cannot see: the battery, the way home and the coarse map of
unmeasured volume. Computed from the state alone, so the flight loop's N = 1 ScanState works too.

`battery_steps`: per UAV, the battery left after the trip home (minus the env's reserve) in units of
the worst one-step cost, divided by 20 and clipped to [-1, 1]. The env's `vec` has this margin as a
battery fraction, where the last few steps before depletion differ by ~0.003; here they differ by
0.05, so the network can time the return to launch.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env import EnvConfig
from lfscan_cli.env.actions import NUM_ACTIONS
from lfscan_cli.env.battery import rtl_cost_frac, worst_step_cost_frac
from lfscan_cli.env.lookahead import new_voxels_after
from lfscan_cli.env.state import ScanState

BATTERY_STEPS_SCALE = 20.0
"""Steps of battery margin that map to 1.0 in the battery_steps feature."""


def extra_vec_size(lookahead: bool, battery_steps: bool = False) -> int:
    """Features added to `vec` by the policy."""
    return (NUM_ACTIONS if lookahead else 0) + (2 if battery_steps else 0)


def policy_vec(
    vec: np.ndarray,
    state: ScanState,
    env_config: EnvConfig,
    lookahead: bool,
    battery_steps: bool = False,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """(N, F + extra) float32: the env's `vec` followed by the policy-side features.

    `mask` is the valid-action mask of `state` if the caller has it (saves recomputing it).
    """
    parts = [np.asarray(vec, dtype=np.float32)]
    if lookahead:
        gains = new_voxels_after(state, env_config, mask).astype(np.float32)
        parts.append(
            np.where(gains < 0, -1.0, gains / np.float32(env_config.spacing_vox + 1)).astype(np.float32)
        )
    if battery_steps:
        margin = state.battery_frac - rtl_cost_frac(state.leader_vox, state.home_vox, env_config)
        margin = margin - env_config.battery_reserve_frac
        steps = margin / (worst_step_cost_frac(env_config)[None, :] * BATTERY_STEPS_SCALE)
        parts.append(np.clip(steps, -1.0, 1.0).astype(np.float32))
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(parts, axis=1)


def return_shield(mask: np.ndarray, state: ScanState, env_config: EnvConfig, steps: float) -> np.ndarray:
    """The action mask with only RETURN left where a UAV's battery margin is down to `steps` steps.

    Margin = battery - cost of the trip home - the env's reserve, per UAV, in units of the worst
    one-step cost. The pair then flies home instead of depleting a battery away from it (a rule,
    like the flight safety's low-battery return, not something the network has to discover from
    the rare steps where returning pays). `steps <= 0` turns it off. Returns a new array.
    """
    from lfscan_cli.env.actions import RETURN

    out = np.array(mask, dtype=bool, copy=True)
    if steps <= 0:
        return out
    margin = state.battery_frac - rtl_cost_frac(state.leader_vox, state.home_vox, env_config)
    low = (margin - env_config.battery_reserve_frac <= steps * worst_step_cost_frac(env_config)[None, :]).any(
        axis=1
    )
    out[low] = False
    out[low, RETURN] = True
    return out
