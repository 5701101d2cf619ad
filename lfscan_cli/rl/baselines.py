"""Rule-based policies the paper compares against: random, lawnmower (boustrophedon), greedy.

All act through the Policy interface on a ScanState with a leading N axis, vectorised over N, and
choose only actions `valid_action_mask` allows. Lawnmower and greedy return to launch when the
battery margin (battery minus the cost of flying home, for the weaker UAV) gets within one step's
worst-case cost of the env's reserve, so they do not deplete; random does not plan at all.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env import EnvConfig, valid_action_mask
from lfscan_cli.env.actions import (
    ACTION_DELTA_VOX,
    DOWN,
    EAST,
    NORTH,
    ORBIT_CCW,
    ORBIT_CW,
    RETURN,
    SOUTH,
    UP,
    WEST,
)
from lfscan_cli.env.battery import rtl_cost_frac, worst_step_cost_frac
from lfscan_cli.env.lookahead import new_voxels_after
from lfscan_cli.env.state import ScanState
from lfscan_cli.errors import ConfigError
from lfscan_cli.world.geometry import NUM_BEARINGS

BASELINES = ("random", "lawnmower", "greedy")


def make_baseline(name: str, env_config: EnvConfig, seed: int = 0, *, survey=None):
    """A baseline policy by name (random, lawnmower, greedy, plume-survey; `survey`: the latter's
    SurveyConfig, rl/survey_config.py, None for its defaults)."""
    if seed < 0:
        raise ConfigError(f"a baseline seed must be >= 0, got {seed}")
    if name == "random":
        return RandomPolicy(env_config, seed)
    if name == "lawnmower":
        return LawnmowerPolicy(env_config, seed)
    if name == "greedy":
        return GreedyPolicy(env_config, seed)
    if name == "plume-survey":  # needs the wind: env_config.gas (lfscan_cli/rl/plume_survey.py)
        from lfscan_cli.rl.plume_survey import PlumeSurveyPolicy

        return PlumeSurveyPolicy(env_config, seed, survey=survey)
    raise ConfigError(f"unknown baseline {name!r} (choose from {', '.join(BASELINES)})")


def _return_needed(state: ScanState, config: EnvConfig) -> np.ndarray:
    """(N,) bool: the next step could leave a UAV without the battery to get home."""
    margin = state.battery_frac - rtl_cost_frac(state.leader_vox, state.home_vox, config)
    # Worst case of one more step: its own cost, the hover, and the trip home growing by one voxel.
    worst = worst_step_cost_frac(config)
    return (margin - config.battery_reserve_frac <= 1.5 * worst[None, :]).any(axis=1)


class RandomPolicy:
    """Uniform over the valid actions (return to launch included), seeded."""

    name = "random"

    def __init__(self, env_config: EnvConfig, seed: int = 0) -> None:
        self.env_config = env_config
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict[str, np.ndarray], state: ScanState) -> np.ndarray:
        mask = valid_action_mask(state, self.env_config)
        # Random keys where valid, -1 where not; the argmax is a uniform choice among the valid.
        keys = np.where(mask, self.rng.random(mask.shape), -1.0)
        return keys.argmax(axis=1).astype(np.int64)

    def reset(self, done_mask: np.ndarray) -> None:
        """Stateless."""


class GreedyPolicy:
    """The action that measures the most new voxels one step ahead.

    Ties (most often: nothing new within one step) go to repeating the previous action, so the pair
    crosses measured space in a straight line instead of dithering, then to a seeded random choice.
    Returns to launch when the battery margin runs out.
    """

    name = "greedy"

    def __init__(self, env_config: EnvConfig, seed: int = 0) -> None:
        self.env_config = env_config
        self.rng = np.random.default_rng(seed)
        self.prev: np.ndarray | None = None

    def act(self, obs: dict[str, np.ndarray], state: ScanState) -> np.ndarray:
        n = state.num
        if self.prev is None or len(self.prev) != n:
            self.prev = np.full(n, -1, dtype=np.int64)
        gains = new_voxels_after(state, self.env_config).astype(np.float64)
        gains[:, RETURN] = -1.0  # return only by the battery rule below
        keys = gains + 0.5 * self.rng.random(gains.shape)
        has_prev = self.prev >= 0
        prev_idx = np.where(has_prev, self.prev, 0)
        keys[np.arange(n), prev_idx] += np.where(has_prev & (gains[np.arange(n), prev_idx] >= 0), 0.6, 0.0)
        action = keys.argmax(axis=1)
        action = np.where(gains.max(axis=1) < 0, RETURN, action)
        action = np.where(_return_needed(state, self.env_config), RETURN, action)
        self.prev = action.astype(np.int64)
        return self.prev.copy()

    def reset(self, done_mask: np.ndarray) -> None:
        if self.prev is not None and len(self.prev) == len(done_mask):
            self.prev[np.asarray(done_mask, dtype=bool)] = -1


class LawnmowerPolicy:
    """Boustrophedon sweep of each altitude layer, follower held across the sweep direction.

    The pair flies east-west lines with the follower due north (or south) of the leader, so the beam
    sweeps a band `spacing + 1` rows wide; at the east or west edge it shifts that many rows on and
    turns back. When a layer is done (the next row shift would leave the grid) it climbs one layer and
    sweeps back the other way. An obstacle ahead is climbed over; once past it the pair descends
    back to the layer's altitude. Returns to launch when the battery margin runs out.
    """

    name = "lawnmower"

    def __init__(self, env_config: EnvConfig, seed: int = 0) -> None:
        self.env_config = env_config
        self.band = env_config.spacing_vox + 1
        self.n = -1
        self.n_bounds: np.ndarray | None = None
        """(N, 2) north range [lo, hi) each pair sweeps (several pairs: its strip); None = the grid."""

    def _alloc(self, state: ScanState) -> None:
        n = state.num
        self.n = n
        self.sweep_e = np.ones(n, dtype=np.int64)  # +1 east, -1 west
        self.row_n = np.ones(n, dtype=np.int64)  # +1 north, -1 south
        self.rows_left = np.zeros(n, dtype=np.int64)
        self.layer_u = state.leader_vox[:, 2].copy()
        self.prev = np.full(n, -1, dtype=np.int64)
        self.fresh = np.ones(n, dtype=bool)

    def reset(self, done_mask: np.ndarray) -> None:
        if self.n >= 0 and len(done_mask) == self.n:
            self.fresh |= np.asarray(done_mask, dtype=bool)

    def act(self, obs: dict[str, np.ndarray], state: ScanState) -> np.ndarray:
        cfg = self.env_config
        n = state.num
        if n != self.n:
            self._alloc(state)
        shape = np.asarray(state.occupied.shape[1:])
        if self.fresh.any():
            f = self.fresh
            # Sweep away from the nearer east/west edge and toward the farther north/south side.
            self.sweep_e[f] = np.where(state.leader_vox[f, 1] < shape[1] / 2, 1, -1)
            mid_n = shape[0] / 2 if self.n_bounds is None else self.n_bounds[f].mean(axis=1)
            self.row_n[f] = np.where(state.leader_vox[f, 0] < mid_n, 1, -1)
            self.rows_left[f] = 0
            self.layer_u[f] = state.leader_vox[f, 2]
            self.prev[f] = -1
            self.fresh[:] = False
        mask = valid_action_mask(state, cfg)
        rows = np.arange(n)
        lead, foll = state.leader_vox, state.follower_vox

        def inside_after(a: int | np.ndarray) -> np.ndarray:
            d = ACTION_DELTA_VOX[a]
            ok_l = np.all((lead + d >= 0) & (lead + d < shape), axis=-1)
            ok_f = np.all((foll + d >= 0) & (foll + d < shape), axis=-1)
            if self.n_bounds is not None:
                lo, hi = self.n_bounds[:, 0], self.n_bounds[:, 1]
                ok_l &= (lead[:, 0] + d[..., 0] >= lo) & (lead[:, 0] + d[..., 0] < hi)
                ok_f &= (foll[:, 0] + d[..., 0] >= lo) & (foll[:, 0] + d[..., 0] < hi)
            return ok_l & ok_f

        sweep_a = np.where(self.sweep_e > 0, EAST, WEST)
        row_a = np.where(self.row_n > 0, NORTH, SOUTH)
        want_b = np.where(self.row_n > 0, 0, 4)
        action = np.full(n, -1, dtype=np.int64)
        undecided = np.ones(n, dtype=bool)

        def choose(cond: np.ndarray, a: int | np.ndarray) -> None:
            nonlocal undecided
            pick = undecided & cond
            action[pick] = a if np.isscalar(a) else np.asarray(a)[pick]
            undecided = undecided & ~pick

        # 1. Battery: go home.
        choose(_return_needed(state, cfg), RETURN)
        # 2. Follower across the sweep direction, on the side of the rows still to do.
        diff = (want_b - state.bearing_idx) % NUM_BEARINGS
        orbit = np.where(diff <= 4, ORBIT_CW, ORBIT_CCW)
        wrong_b = diff != 0
        choose(wrong_b & mask[rows, orbit], orbit)
        choose(wrong_b & mask[:, UP], UP)
        # 3. Back down to the layer once past an obstacle (only right after a horizontal move).
        horiz_prev = np.isin(self.prev, (NORTH, SOUTH, EAST, WEST))
        choose((lead[:, 2] > self.layer_u) & horiz_prev & mask[:, DOWN], DOWN)
        # 4. Shifting rows between two sweep lines.
        shifting = self.rows_left > 0
        row_out = ~inside_after(row_a)
        layer_done = shifting & row_out
        if layer_done.any():
            # Next layer: one voxel up, sweep the rows back the other way.
            self.rows_left[layer_done] = 0
            self.row_n[layer_done] *= -1
            self.layer_u[layer_done] = np.minimum(self.layer_u[layer_done] + 1, shape[2] - 1)
        choose(layer_done & mask[:, UP], UP)
        go_row = shifting & ~row_out & mask[rows, row_a]
        choose(go_row, row_a)
        self.rows_left[go_row & (action == row_a)] -= 1
        choose(shifting & ~row_out & mask[:, UP], UP)
        # 5. Sweeping along a line.
        sweep_out = ~inside_after(sweep_a)
        turn = undecided & sweep_out
        if turn.any():
            self.sweep_e[turn] *= -1
            self.rows_left[turn] = self.band
            row_now = np.where(self.row_n > 0, NORTH, SOUTH)
            can = turn & inside_after(row_now) & mask[rows, row_now]
            choose(can, row_now)
            self.rows_left[can & (action == row_now)] -= 1
        choose(mask[rows, sweep_a], sweep_a)
        choose(mask[:, UP], UP)
        # 6. Boxed in: any valid move, else go home.
        for a in (NORTH, SOUTH, EAST, WEST, DOWN, ORBIT_CW, ORBIT_CCW):
            choose(mask[:, a], a)
        choose(np.ones(n, dtype=bool), RETURN)
        self.prev = action.copy()
        return action
