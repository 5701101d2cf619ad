"""The gas figure's terrain-following layer (pure array work on a real world grid; < 0.1 s)."""

from __future__ import annotations

import numpy as np

from lfscan_cli.plots.gas import ground_top, terrain_layer
from lfscan_cli.world.grid import World


def test_terrain_layer_follows_the_ground_not_a_fixed_altitude():
    occ = np.zeros((6, 5, 8), dtype=bool)
    occ[:, :, 0] = True
    occ[3:, :, :4] = True  # a 4-voxel hill over the north half
    occ[1, 1, :8] = True  # a column occupied to the top
    w = World(occ, 4.0)
    assert np.array_equal(ground_top(occ), w.ground_top_vox())
    field = np.zeros(occ.shape)
    field[:3, :, 1] = 1.0  # a ground-hugging plume: one layer above the low ground ...
    field[3:, :, 4] = 1.0  # ... and one layer above the hill
    vals, inside = terrain_layer(field, occ, 0)
    assert np.all(vals[inside] == 1.0)  # a fixed altitude (layer 1) would be 0 over the hill
    assert np.all(field[3:, :, 1] == 0.0)
    assert not inside[1, 1] and inside.sum() == occ.shape[0] * occ.shape[1] - 1
    vals2, _ = terrain_layer(field, occ, 1)
    assert np.all(vals2 == 0.0)
