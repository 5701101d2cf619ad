"""The simulator's fast NED -> WGS84 conversion agrees with pymap3d to well under a millimetre."""

from __future__ import annotations

import math
import random

from lfscan_cli.sim.geo import NedToLla, exact_lla

ORIGIN = (-35.363261, 149.165230, 584.0)


def _error_m(a, b) -> float:
    north = (a[0] - b[0]) * 111_320.0
    east = (a[1] - b[1]) * 111_320.0 * math.cos(math.radians(b[0]))
    return math.sqrt(north * north + east * east + (a[2] - b[2]) ** 2)


def test_linearised_conversion_matches_pymap3d_along_a_flight() -> None:
    rng = random.Random(3)
    to_lla = NedToLla(ORIGIN)
    worst = 0.0
    p = [0.0, 0.0, 0.0]
    for _ in range(2000):  # a random walk over ~1 km, as a vehicle's own positions come
        p = [p[0] + rng.uniform(-3, 3), p[1] + rng.uniform(-3, 3), min(p[2] + rng.uniform(-1, 1), 0.0)]
        q = (p[0] + rng.gauss(0, 0.3), p[1] + rng.gauss(0, 0.3), p[2])
        worst = max(worst, _error_m(to_lla(*q), exact_lla(q, ORIGIN)))
    for far in ((1500.0, -900.0, -120.0), (-20_000.0, 5000.0, -300.0)):  # jumps re-anchor: exact
        assert _error_m(to_lla(*far), exact_lla(far, ORIGIN)) < 1e-6
    assert worst < 1e-3
