"""A several-pair run's trajectory figure draws every pair, pair 1 in the single-pair colours."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from lfscan_cli.flight.report import write_coverage
from lfscan_cli.plots.flight import FOLLOWER_COLOR, LEADER_COLOR, _load, _roles, plot_trajectory
from lfscan_cli.world import WorldConfig, generate_world


class Sample(NamedTuple):
    t_unix_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float


def _track(world, n0: float, e0: float) -> list[Sample]:
    import pymap3d

    out = []
    for k in range(20):
        lat, lon, alt = pymap3d.ned2geodetic(n0 + k, e0, -20.0, *world.origin_lla)
        out.append(Sample(1000.0 + k, float(lat), float(lon), float(alt), 1.0, 0.0, 0.0))
    return out


def test_trajectory_of_three_pairs(tmp_path) -> None:
    world = generate_world(WorldConfig(size_n_vox=16, size_e_vox=16, size_u_vox=8), 0)
    tracks = {}
    for p in (1, 2, 3):
        tracks[f"leader{p}"] = (_track(world, 5.0 * p, 10.0), np.zeros(3))
        tracks[f"follower{p}"] = (_track(world, 5.0 * p, 20.0), np.zeros(3))
    tracks["leader"], tracks["follower"] = tracks["leader1"], tracks["follower1"]
    write_coverage(tmp_path, world, np.zeros(world.shape, bool), np.zeros(3, np.int64), [], tracks)
    roles = _roles(_load(tmp_path))
    assert [r[0] for r in roles] == ["leader1", "follower1", "leader2", "follower2", "leader3", "follower3"]
    assert roles[0][1] == LEADER_COLOR and roles[1][1] == FOLLOWER_COLOR
    assert len({r[1] for r in roles}) == 6 and roles[3][3] == "--"
    (path,) = plot_trajectory([tmp_path], tmp_path / "t.png")
    assert path.stat().st_size > 10_000
    single = {k: v for k, v in _load(tmp_path).items() if not k[-7:-6].isdigit()}
    assert [r[0] for r in _roles(single)] == ["leader", "follower"]
