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

`unmeasured_pull` (for campaigns: later sorties start where the near volume is measured): from the
coarse global map in `vec` (the free, unmeasured voxels of each coarse block), the potential
phi(q) = sum_b U_b exp(-|q - c_b| / L) / sum_b U_b (U_b the block's unmeasured free voxels, c_b its
centre, L the mean block edge), and per move (north, south, east, west, up, down) the relative
change L * (phi(leader + move) - phi(leader)) / phi(leader), clipped to [-1, 1], then phi(leader)
itself: 7 values that point at the nearest large unmeasured volume, whatever the block layout (the
network would otherwise have to learn the geometry of the 32 block fractions and its position).
"""

from __future__ import annotations

import functools

import numpy as np

from lfscan_cli.env import EnvConfig
from lfscan_cli.env.actions import NUM_ACTIONS
from lfscan_cli.env.battery import rtl_cost_frac, worst_step_cost_frac
from lfscan_cli.env.lookahead import new_voxels_after
from lfscan_cli.env.state import ScanState

BATTERY_STEPS_SCALE = 20.0
"""Steps of battery margin that map to 1.0 in the battery_steps feature."""


PULL_FEATURES = 7
"""unmeasured_pull: six moves and the potential at the leader."""


def extra_vec_size(lookahead: bool, battery_steps: bool = False, unmeasured_pull: bool = False) -> int:
    """Features added to `vec` by the policy."""
    return (
        (NUM_ACTIONS if lookahead else 0)
        + (2 if battery_steps else 0)
        + (PULL_FEATURES if unmeasured_pull else 0)
    )


def policy_vec(
    vec: np.ndarray,
    state: ScanState,
    env_config: EnvConfig,
    lookahead: bool,
    battery_steps: bool = False,
    mask: np.ndarray | None = None,
    unmeasured_pull: bool = False,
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
    if unmeasured_pull:
        parts.append(pull_features(vec, state.leader_vox, env_config))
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


@functools.lru_cache(maxsize=8)
def _coarse_geometry(
    shape: tuple[int, int, int], blocks: tuple[int, int, int]
) -> tuple[np.ndarray, np.ndarray, float]:
    """Block volumes (B,), block centres (B, 3) in voxel coordinates and the mean block edge, for the
    blocks of env/observation.py's `coarse_block_index` (edge ceil(size / blocks), n-major order)."""
    edges = [-(-s // b) for s, b in zip(shape, blocks, strict=True)]
    lo = [np.arange(b) * e for b, e in zip(blocks, edges, strict=True)]
    ext = [np.minimum(lo_a + e, s) - lo_a for lo_a, e, s in zip(lo, edges, shape, strict=True)]
    mid = [lo_a + x / 2.0 for lo_a, x in zip(lo, ext, strict=True)]
    c = np.stack(np.meshgrid(*mid, indexing="ij"), axis=-1).reshape(-1, 3)
    vol = np.einsum("i,j,k->ijk", *[x.astype(np.float64) for x in ext]).reshape(-1)
    return vol, c, float(np.mean(edges))


def pull_features(vec: np.ndarray, leader_vox: np.ndarray, env_config: EnvConfig) -> np.ndarray:
    """(N, 7) float32 `unmeasured_pull` features (module docstring) from the env's `vec` (N, F)."""
    from lfscan_cli.env.observation import coarse_block_count, vec_layout

    n = len(vec)
    if not coarse_block_count(env_config):
        return np.zeros((n, PULL_FEATURES), dtype=np.float32)
    vol, centres, edge = _coarse_geometry(tuple(env_config.world.shape), tuple(env_config.coarse_blocks))
    frac = np.asarray(vec, dtype=np.float64)[:, vec_layout(env_config)["coarse_unmeasured"]]
    u = frac * vol[None, :]
    # Leader voxel centre and its six neighbours against every block centre: (N, 7, B) distances.
    rel = (np.asarray(leader_vox, dtype=np.float64) + 0.5)[:, None, :] - centres[None, :, :]  # (N, B, 3)
    pts = rel[:, None, :, :] + _PULL_STEPS[None, :, None, :]
    d = np.sqrt(np.einsum("nkbi,nkbi->nkb", pts, pts))
    phi = np.einsum("nkb,nb->nk", np.exp(d * (-1.0 / edge)), u) / np.maximum(u.sum(axis=1), 1e-9)[:, None]
    out = np.empty((n, PULL_FEATURES), dtype=np.float32)
    base = phi[:, :1]
    out[:, :6] = np.clip(edge * (phi[:, 1:] - base) / np.maximum(base, 1e-9), -1.0, 1.0)
    out[:, 6] = np.clip(phi[:, 0], 0.0, 1.0)
    return out


def _pull_steps() -> np.ndarray:
    from lfscan_cli.env.actions import ACTION_DELTA_VOX

    return np.vstack([np.zeros(3), ACTION_DELTA_VOX[:6]]).astype(np.float64)


_PULL_STEPS = _pull_steps()
"""Offsets of the leader's voxel and its six neighbours (north, south, east, west, up, down)."""
