"""The voxel-count kernel against a one-point-at-a-time reference, on random points (both code paths)."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.sites import voxelize
from lfscan_cli.sites.voxelize import voxel_counts, voxel_counts_reference, voxelize_points


@pytest.mark.parametrize("shape,n", [((7, 5, 3), 500), ((300, 300, 200), 2000), ((1, 1, 1), 3)])
def test_voxel_counts_equal_reference(shape, n) -> None:
    rng = np.random.default_rng(sum(shape) + n)
    # Clustered points so that many voxels get several.
    ijk = np.stack([rng.integers(0, s, size=n) // 1 for s in shape], axis=1)
    ijk = np.concatenate([ijk, ijk[: n // 3]])
    idx, counts = voxel_counts(ijk, shape)
    ref = voxel_counts_reference(ijk, shape)
    got = {
        tuple(int(v) for v in np.unravel_index(i, shape)): int(c) for i, c in zip(idx, counts, strict=True)
    }
    assert got == ref
    assert np.all(np.diff(idx) > 0)


def test_sort_path_equals_bincount_path(monkeypatch) -> None:
    rng = np.random.default_rng(3)
    ijk = rng.integers(0, 20, size=(5000, 3))
    a = voxel_counts(ijk, (20, 20, 20))
    monkeypatch.setattr(voxelize, "_BINCOUNT_MAX", 0)
    b = voxel_counts(ijk, (20, 20, 20))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_voxelize_points_min_points() -> None:
    xyz = np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [1.5, 0.1, 0.1], [2.9, 2.9, 2.9]])
    assert sorted(map(tuple, voxelize_points(xyz, 1.0).tolist())) == [(0, 0, 0), (1, 0, 0), (2, 2, 2)]
    assert voxelize_points(xyz, 1.0, min_points=2).tolist() == [[0, 0, 0]]
