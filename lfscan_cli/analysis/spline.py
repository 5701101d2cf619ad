"""Natural cubic spline interpolation in numpy (no scipy import: it costs more than a whole latency run).

Same curve as `scipy.interpolate.CubicSpline(x, y, bc_type="natural")`; tests compare the two.
"""

from __future__ import annotations

import numpy as np


class NaturalCubicSpline:
    """Interpolating cubic spline with zero second derivative at both ends; NaN outside [x0, xn]."""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.ndim != 1 or x.shape != y.shape or x.size < 2:
            raise ValueError("x and y must be 1-D of the same length >= 2")
        h = np.diff(x)
        if (h <= 0).any():
            raise ValueError("x must be strictly increasing")
        n = x.size
        m = np.zeros(n)
        if n > 2:
            slope = np.diff(y) / h
            rhs = 6.0 * np.diff(slope)  # rows 1..n-2
            diag = 2.0 * (h[:-1] + h[1:])
            off = h[1:-1]
            m[1:-1] = _solve_tridiagonal(off, diag, off, rhs)
        self.x, self.y, self.h, self.m = x, y, h, m

    def __call__(self, xq: np.ndarray) -> np.ndarray:
        xq = np.asarray(xq, dtype=np.float64)
        x, y, h, m = self.x, self.y, self.h, self.m
        i = np.clip(np.searchsorted(x, xq, side="right") - 1, 0, x.size - 2)
        hi = h[i]
        a = x[i + 1] - xq
        b = xq - x[i]
        mi, mj = m[i], m[i + 1]
        out = (
            (mi * a**3 + mj * b**3) / (6.0 * hi)
            + (y[i] / hi - mi * hi / 6.0) * a
            + (y[i + 1] / hi - mj * hi / 6.0) * b
        )
        outside = (xq < x[0]) | (xq > x[-1])
        if outside.any():
            out = np.where(outside, np.nan, out)
        return out


def _solve_tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Thomas algorithm for a diagonally dominant tridiagonal system (lower/upper of length n-1)."""
    n = diag.size
    if n == 1:
        return rhs / diag
    lo, up = lower.tolist(), upper.tolist()
    c = [0.0] * (n - 1)
    d = [0.0] * n
    dg, r = diag.tolist(), rhs.tolist()
    c[0] = up[0] / dg[0]
    d[0] = r[0] / dg[0]
    for k in range(1, n):
        den = dg[k] - lo[k - 1] * c[k - 1]
        if k < n - 1:
            c[k] = up[k] / den
        d[k] = (r[k] - lo[k - 1] * d[k - 1]) / den
    out = [0.0] * n
    out[-1] = d[-1]
    for k in range(n - 2, -1, -1):
        out[k] = d[k] - c[k] * out[k + 1]
    return np.asarray(out)
