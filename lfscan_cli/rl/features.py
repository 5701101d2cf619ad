"""Policy-side input features computed from the ScanState, appended to the env's `vec` observation.

`lookahead`: for each of the nine actions, the voxels the beam would newly measure after it,
divided by the beam length (spacing + 1 voxels), and -1 where the action is blocked (the same one-
step count the greedy baseline maximises; RETURN is 0). The window shows the measured voxels only
around the leader; this tells the network directly what each move would gain, so it can spend its
capacity on what the greedy rule cannot see: the battery, the way home and the coarse map of
unmeasured volume. Computed from the state alone, so the flight loop's N = 1 ScanState works too.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env import EnvConfig
from lfscan_cli.env.actions import NUM_ACTIONS
from lfscan_cli.env.state import ScanState


def extra_vec_size(lookahead: bool) -> int:
    """Features added to `vec` by the policy."""
    return NUM_ACTIONS if lookahead else 0


def policy_vec(vec: np.ndarray, state: ScanState, env_config: EnvConfig, lookahead: bool) -> np.ndarray:
    """(N, F + extra) float32: the env's `vec` followed by the policy-side features."""
    if not lookahead:
        return np.asarray(vec, dtype=np.float32)
    from lfscan_cli.rl.baselines import new_voxels_after

    gains = new_voxels_after(state, env_config).astype(np.float32)
    gains = np.where(gains < 0, -1.0, gains / np.float32(env_config.spacing_vox + 1))
    return np.concatenate([np.asarray(vec, dtype=np.float32), gains.astype(np.float32)], axis=1)
