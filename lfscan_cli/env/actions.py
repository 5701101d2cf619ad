"""The nine actions of the scan environment (DESIGN.md), shared by env, policies and flight."""

from __future__ import annotations

import numpy as np

NORTH, SOUTH, EAST, WEST, UP, DOWN, ORBIT_CW, ORBIT_CCW, RETURN = range(9)
NUM_ACTIONS = 9
ACTION_NAMES = ("north", "south", "east", "west", "up", "down", "orbit_cw", "orbit_ccw", "return")

# Pair translation per action in voxels, axes (n, e, u); orbit and return move nothing here.
ACTION_DELTA_VOX = np.array(
    [
        [1, 0, 0],
        [-1, 0, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, 0, 1],
        [0, 0, -1],
        [0, 0, 0],
        [0, 0, 0],
        [0, 0, 0],
    ],
    dtype=np.int64,
)

# Bearing change per action (orbit clockwise is b+1, counter-clockwise b-1, mod 8).
ACTION_BEARING_STEP = np.array([0, 0, 0, 0, 0, 0, 1, -1, 0], dtype=np.int64)
