"""Per-config constants shared by the env and the pure functions: formation, beam and orbit geometry, costs.

Built once per config (`make_tables`, cached) and read-only, so the batched env, the pure reference
functions, the policies' features and the flight loop all use the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfscan_cli.env.actions import NUM_ACTIONS
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.world.geometry import (
    NUM_BEARINGS,
    bresenham3d,
    formation_offsets_table,
    orbit_arc_length_vox,
    orbit_arc_offsets,
)


@dataclass(frozen=True)
class Tables:
    """Per-config constants shared by the env and the pure functions (offsets, costs)."""

    formation: np.ndarray
    """(8, 3) int64 follower offset from the leader per bearing."""
    line_offsets: np.ndarray
    """(8, K) -> (8, K, 3) int64 beam voxels relative to the leader per bearing, padded with the end point."""
    line_valid: np.ndarray
    """(8, K) bool: which entries of line_offsets are real (not padding)."""
    arc_offsets: np.ndarray
    """(8, 2, Ka, 3) int64 follower orbit path relative to the leader per bearing and direction (cw, ccw)."""
    arc_cost_frac: np.ndarray
    """(8, 2) float64 follower battery for that orbit step."""
    move_cost_frac: np.ndarray
    """(2, 9) float64 leader/follower battery per action when the move happens (no hover)."""
    hover_frac: np.ndarray
    """(2,) float64 leader/follower battery per step."""
    step_drain_frac: np.ndarray
    """(9 * 2, 2) float64: row action * 2 + happened, the leader/follower battery of that step without
    the orbit arc: the hover rate plus, when the move happened, its cost (as the one float sum)."""
    rates: np.ndarray
    """(2, 3) float64 per UAV: horizontal, climb, descend battery per voxel (for the trip home)."""


def make_tables(config: EnvConfig) -> Tables:
    """Precompute the formation, beam and orbit geometry and the cost tables for `config` (cached)."""
    key = (
        config.spacing_vox,
        config.follower_horizontal_frac_per_vox,
        config.leader_horizontal_frac_per_vox,
        config.leader_climb_frac_per_vox,
        config.leader_descend_frac_per_vox,
        config.follower_climb_frac_per_vox,
        config.follower_descend_frac_per_vox,
        config.leader_hover_frac_per_step,
        config.follower_hover_frac_per_step,
    )
    hit = _TABLES.get(key)
    if hit is None:
        hit = _TABLES[key] = _make_tables(config)
    return hit


_TABLES: dict[tuple, Tables] = {}


def _make_tables(config: EnvConfig) -> Tables:
    s = config.spacing_vox
    form = formation_offsets_table(s)
    lines = [bresenham3d(np.zeros(3, dtype=np.int64), form[b]) for b in range(NUM_BEARINGS)]
    k = max(len(x) for x in lines)
    line_offsets = np.zeros((NUM_BEARINGS, k, 3), dtype=np.int64)
    line_valid = np.zeros((NUM_BEARINGS, k), dtype=bool)
    for b, ln in enumerate(lines):
        line_offsets[b, : len(ln)] = ln
        line_offsets[b, len(ln) :] = ln[-1]
        line_valid[b, : len(ln)] = True
    arcs = [[orbit_arc_offsets(b, d, s) for d in (1, -1)] for b in range(NUM_BEARINGS)]
    ka = max(len(a) for row in arcs for a in row)
    arc_offsets = np.zeros((NUM_BEARINGS, 2, ka, 3), dtype=np.int64)
    arc_cost = np.zeros((NUM_BEARINGS, 2), dtype=np.float64)
    for b in range(NUM_BEARINGS):
        for j, d in enumerate((1, -1)):
            a = arcs[b][j]
            arc_offsets[b, j, : len(a)] = a
            arc_offsets[b, j, len(a) :] = a[-1]
            arc_cost[b, j] = orbit_arc_length_vox(b, d, s) * config.follower_horizontal_frac_per_vox
    rates = np.array(
        [
            [
                config.leader_horizontal_frac_per_vox,
                config.leader_climb_frac_per_vox,
                config.leader_descend_frac_per_vox,
            ],
            [
                config.follower_horizontal_frac_per_vox,
                config.follower_climb_frac_per_vox,
                config.follower_descend_frac_per_vox,
            ],
        ],
        dtype=np.float64,
    )
    move = np.zeros((2, NUM_ACTIONS), dtype=np.float64)
    for u in range(2):
        move[u, 0:4] = rates[u, 0]
        move[u, 4] = rates[u, 1]
        move[u, 5] = rates[u, 2]
    hover = np.array([config.leader_hover_frac_per_step, config.follower_hover_frac_per_step])
    happened = np.array([0.0, 1.0])
    step = (hover + move.T[:, None, :] * happened[None, :, None]).reshape(-1, 2)
    for arr in (form, line_offsets, line_valid, arc_offsets, arc_cost, move, hover, step, rates):
        arr.setflags(write=False)
    return Tables(form, line_offsets, line_valid, arc_offsets, arc_cost, move, hover, step, rates)
