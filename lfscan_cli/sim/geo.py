"""Simulator frame (NED metres from the reference home) to WGS84, fast enough for every message.

pymap3d does the geodesy; it costs ~0.4 ms a call on scalars, and the simulator converts a position
for every GLOBAL_POSITION_INT, GPS_RAW_INT and log row (hundreds a second with eight vehicles). So
`NedToLla` asks pymap3d for the exact answer at an anchor point and for its derivatives there (by
differences over 1 m), and converts points near the anchor with that Jacobian; a point farther than
`REANCHOR_M` from the anchor (on any axis) becomes the new anchor. The neglected curvature term is
at most (sqrt(3) * REANCHOR_M)^2 / (2 * 6.36e6 m) = 0.6 mm (tests check it against pymap3d). Use one
converter per stream of nearby points (a vehicle's own position), not for points far apart.
"""

from __future__ import annotations

import pymap3d

REANCHOR_M = 50.0
_STEP_M = 1.0

Lla = tuple[float, float, float]


def exact_lla(ned: tuple[float, float, float], origin_lla: Lla) -> Lla:
    """pymap3d's ned2geodetic as plain floats (degrees, degrees, metres AMSL)."""
    lat, lon, alt = pymap3d.ned2geodetic(*ned, *origin_lla)
    return float(lat), float(lon), float(alt)


class NedToLla:
    """NED metres from `origin_lla` to (lat_deg, lon_deg, alt_m), linearised around a moving anchor."""

    def __init__(self, origin_lla: Lla) -> None:
        self.origin_lla = origin_lla
        self._anchor: tuple[float, float, float] | None = None

    def _reanchor(self, n: float, e: float, d: float) -> None:
        o = self.origin_lla
        base = exact_lla((n, e, d), o)
        dn = exact_lla((n + _STEP_M, e, d), o)
        de = exact_lla((n, e + _STEP_M, d), o)
        dd = exact_lla((n, e, d + _STEP_M), o)
        self._anchor = (n, e, d)
        self._base = base
        # Jacobian rows: d(lat, lon, alt) / d(north, east, down), per metre.
        self._jn = tuple((a - b) / _STEP_M for a, b in zip(dn, base, strict=True))
        self._je = tuple((a - b) / _STEP_M for a, b in zip(de, base, strict=True))
        self._jd = tuple((a - b) / _STEP_M for a, b in zip(dd, base, strict=True))

    def __call__(self, n: float, e: float, d: float) -> Lla:
        a = self._anchor
        if (
            a is None
            or abs(n - a[0]) > REANCHOR_M
            or abs(e - a[1]) > REANCHOR_M
            or abs(d - a[2]) > REANCHOR_M
        ):
            self._reanchor(n, e, d)
            return self._base
        xn, xe, xd = n - a[0], e - a[1], d - a[2]
        b, jn, je, jd = self._base, self._jn, self._je, self._jd
        return (
            b[0] + jn[0] * xn + je[0] * xe + jd[0] * xd,
            b[1] + jn[1] * xn + je[1] * xe + jd[1] * xd,
            b[2] + jn[2] * xn + je[2] * xe + jd[2] * xd,
        )
