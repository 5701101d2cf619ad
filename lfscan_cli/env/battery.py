"""The battery rules of the scan environment, as pure functions of arrays (any N, N = 1 in flight).

Batteries are movement budgets in [0, 1] (fractions of a full battery), one per UAV (leader,
follower). The batched env, the flight mission and the tests all drain them with `step_drain_frac`
and price the way home with `rtl_cost_frac`; nothing else writes these rules down.

- Every step but return costs each UAV its hover rate.
- A move (north .. down) that happens adds each UAV's horizontal, climb or descend rate.
- An orbit that happens adds the follower's arc length times its horizontal rate (the leader hovers);
  the arc is the one from the bearing the orbit starts at.
- Return to launch costs each UAV the trip home and nothing else.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env.actions import ORBIT_CCW, ORBIT_CW, RETURN
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.tables import Tables, make_tables

_ACTIONS = np.arange(9)
_IS_ORBIT = (_ACTIONS == ORBIT_CW) | (_ACTIONS == ORBIT_CCW)
_ORBIT_DIR = (_ACTIONS == ORBIT_CCW).astype(np.int64)  # 0 clockwise (and every other action), 1 ccw
_IS_RETURN = _ACTIONS == RETURN


def step_drain_frac(
    tables: Tables | EnvConfig,
    action: np.ndarray,
    happened: np.ndarray,
    bearing_idx: np.ndarray,
    home_cost_frac: np.ndarray,
) -> np.ndarray:
    """(N, 2) float64: battery each UAV (leader, follower) spends on one step; a fresh array.

    `action` (N,) int in 0..8; `happened` (N,) bool: the move or orbit was carried out (False for a
    blocked one: the pair hovered); `bearing_idx` (N,) the follower's bearing before the step (an
    orbit's arc starts there); `home_cost_frac` (N, 2) the trip home from where the pair is
    (`rtl_cost_frac`), which is what a RETURN costs. `tables` is `make_tables(config)` or the config.
    """
    t = tables if isinstance(tables, Tables) else make_tables(tables)
    action = np.asarray(action, dtype=np.int64)
    happened = np.asarray(happened, dtype=bool)
    drain = t.step_drain_frac[action * 2 + happened]
    # + 0.0 where no orbit happened: the same float sum for every row.
    arc = t.arc_cost_frac[np.asarray(bearing_idx, dtype=np.int64), _ORBIT_DIR[action]]
    drain[:, 1] += arc * (_IS_ORBIT[action] & happened)
    np.copyto(drain, home_cost_frac, where=_IS_RETURN[action][:, None])
    return drain


def rtl_cost_frac(leader_vox: np.ndarray, home_vox: np.ndarray, config: EnvConfig) -> np.ndarray:
    """(N, 2) float64: leader and follower battery needed to fly home from here.

    Return to launch flies the pair in formation straight back until the leader is over its launch
    voxel, so both UAVs travel the leader's displacement: horizontal distance (Euclidean, voxels) times
    each UAV's horizontal rate, plus the height change times its climb or descend rate.
    """
    return rtl_cost_frac_from_rates(np.asarray(leader_vox), np.asarray(home_vox), make_tables(config).rates)


def rtl_cost_frac_from_rates(leader_vox: np.ndarray, home_vox: np.ndarray, rates: np.ndarray) -> np.ndarray:
    """`rtl_cost_frac` with the (2, 3) rate table of `make_tables(config).rates` given directly."""
    d = home_vox - leader_vox
    horiz = np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).astype(np.float64))
    up = np.maximum(d[:, 2], 0).astype(np.float64)
    down = np.maximum(-d[:, 2], 0).astype(np.float64)
    return (
        horiz[:, None] * rates[None, :, 0]
        + up[:, None] * rates[None, :, 1]
        + down[:, None] * rates[None, :, 2]
    )


def worst_step_cost_frac(config: EnvConfig | Tables) -> np.ndarray:
    """(2,) leader/follower: the most battery one step can take, the trip home growing included."""
    t = config if isinstance(config, Tables) else make_tables(config)
    worst = t.move_cost_frac.max(axis=1) + t.hover_frac + t.rates.max(axis=1)
    worst[1] = max(worst[1], float(t.arc_cost_frac.max()) + t.hover_frac[1] + t.rates[1].max())
    return worst
