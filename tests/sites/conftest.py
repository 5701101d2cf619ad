"""Real geodata (../shared/real-geodata next to the project) and small independent readers of it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import shared_path

GEODATA = Path(os.environ.get("LFSCAN_GEODATA") or shared_path("real-geodata"))


def geodata(name: str) -> Path:
    """Path of a shared real-data file; skips the test (with the reason) when it is absent."""
    p = GEODATA / name
    if not p.exists():
        pytest.skip(f"real geodata {p} not present (shared/real-geodata is not next to this checkout)")
    return p


def column_centres_lonlat(world) -> tuple[np.ndarray, np.ndarray]:
    """Lon, lat of every column centre of a world, through the World's own frame (voxel_to_lla)."""
    x, y, _ = world.shape
    idx = np.stack(np.meshgrid(np.arange(x), np.arange(y), indexing="ij"), axis=-1)
    idx = np.concatenate([idx, np.zeros((x, y, 1), dtype=np.int64)], axis=-1)
    lat, lon, _ = world.voxel_to_lla(idx)
    return np.asarray(lon), np.asarray(lat)


def surface_alt_m(world) -> np.ndarray:
    """(X, Y) altitude AMSL of the top face of each column's solid part, through pymap3d.

    The world's up is the origin's tangent-plane normal, so far from the origin the same up index
    is a lower altitude (the Earth curves away: 8 cm at 1 km, 35 m at 21 km).
    """
    import pymap3d

    x, y, _ = world.shape
    v = world.voxel_m
    n = (np.arange(x)[:, None] + 0.5) * v + np.zeros((1, y))
    e = (np.arange(y)[None, :] + 0.5) * v + np.zeros((x, 1))
    _, _, alt = pymap3d.ned2geodetic(n, e, -world.ground_top_vox() * v, *world.origin_lla)
    return np.asarray(alt)
