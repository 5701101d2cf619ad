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
    """Tridiagonal solve by cyclic reduction: O(log n) vectorised passes instead of a Python loop.

    `lower`/`upper` have length n-1 (sub- and super-diagonal). Stable for the diagonally dominant
    systems of spline fitting.
    """
    n = diag.size
    a = np.zeros(n)
    c = np.zeros(n)
    a[1:] = lower
    c[:-1] = upper
    return _cr(a, diag.astype(np.float64), c, rhs.astype(np.float64))


def _cr(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    n = b.size
    if n == 1:
        return d / b
    if n == 2:
        det = b[0] * b[1] - c[0] * a[1]
        return np.array([(d[0] * b[1] - c[0] * d[1]) / det, (b[0] * d[1] - a[1] * d[0]) / det])
    # Eliminate the even unknowns from the odd equations; solve the half-size system; back-substitute.
    i = np.arange(1, n, 2)
    has_next = i + 1 < n
    nxt = np.minimum(i + 1, n - 1)
    alpha = -a[i] / b[i - 1]
    gamma = np.where(has_next, -c[i] / b[nxt], 0.0)
    a2 = alpha * a[i - 1]
    b2 = b[i] + alpha * c[i - 1] + gamma * np.where(has_next, a[nxt], 0.0)
    c2 = gamma * np.where(has_next, c[nxt], 0.0)
    d2 = d[i] + alpha * d[i - 1] + gamma * np.where(has_next, d[nxt], 0.0)
    x = np.empty(n)
    x[i] = _cr(a2, b2, c2, d2)
    e = np.arange(0, n, 2)
    left = np.where(e > 0, x[np.maximum(e - 1, 0)], 0.0)
    right = np.where(e + 1 < n, x[np.minimum(e + 1, n - 1)], 0.0)
    x[e] = (d[e] - a[e] * left - c[e] * right) / b[e]
    return x
