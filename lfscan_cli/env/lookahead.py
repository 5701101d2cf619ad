"""One step ahead: what the beam would newly measure after each action (env mechanics, no policy).

The greedy baseline maximises it, the learned policy gets it as input features (rl/features.py);
both read it from here, so neither policy module needs the other.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.observation import valid_action_mask
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.tables import make_tables
from lfscan_cli.world.geometry import NUM_BEARINGS


def new_voxels_after(state: ScanState, config: EnvConfig, mask: np.ndarray | None = None) -> np.ndarray:
    """(N, 9) int64: voxels the beam would newly measure after each action, -1 where invalid.

    For a move the pair translates, for an orbit the follower ends at the next bearing; the beam is
    the Bresenham line leader -> follower at the end of the step, counted only when all of it is free
    and inside the grid. RETURN measures nothing (0). `mask` is the valid-action mask of `state` when
    the caller has it already (it is computed otherwise). All eight actions are looked at in one
    vectorized pass (it runs every training step).
    """
    t = make_tables(config)
    n = state.num
    if mask is None:
        mask = valid_action_mask(state, config)
    shape = np.asarray(state.occupied.shape[1:])
    b = (state.bearing_idx[:, None] + ACTION_BEARING_STEP[None, :8]) % NUM_BEARINGS  # (N, 8)
    leader = state.leader_vox[:, None, :] + ACTION_DELTA_VOX[None, :8]  # (N, 8, 3)
    pts = leader[:, :, None, :] + t.line_offsets[b]  # (N, 8, K, 3)
    inside = ((pts >= 0) & (pts < shape)).all(axis=-1)
    c = np.clip(pts, 0, shape - 1)
    rows = np.arange(n)[:, None, None]
    occ = state.occupied[rows, c[..., 0], c[..., 1], c[..., 2]]
    meas = state.measured[rows, c[..., 0], c[..., 1], c[..., 2]]
    clear = (inside & ~occ).all(axis=-1)
    fresh = (~meas & t.line_valid[b]).sum(axis=-1)
    gains = np.zeros((n, 9), dtype=np.int64)
    gains[:, :8] = np.where(clear, fresh, 0)
    return np.where(mask, gains, -1)
