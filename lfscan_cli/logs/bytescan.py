"""Byte-level pieces shared by the tlog and DataFlash scanners: the file as one numpy byte array,
row gathers at many offsets, and pointer doubling over a record chain."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from lfscan_cli.errors import LogError


def read_bytes(path: Path) -> np.ndarray:
    """The file as a read-only uint8 array: memory-mapped (no copy of a large log), else read."""
    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size > 0:
            try:
                return np.asarray(np.memmap(path, dtype=np.uint8, mode="r"))
            except (OSError, ValueError):
                pass  # not mappable (e.g. a special file): read it instead
        raw = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"no such log: {path}") from None
    except IsADirectoryError:
        raise LogError(f"{path} is a folder, not a log file") from None
    except OSError as e:
        raise LogError(f"cannot read {path}: {e.strerror or e}") from None
    return np.frombuffer(raw, dtype=np.uint8)


def gather(buf: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    """(len(pos), width) bytes starting at each pos; positions past the end read as 0."""
    pos = np.asarray(pos, dtype=np.int64)
    if pos.size == 0:
        return np.zeros((0, width), dtype=np.uint8)
    if int(pos.max()) + width > buf.size:
        # Rare (a short record at the very end): pad a copy instead of masking every gather.
        buf = np.concatenate([buf, np.zeros(width, dtype=np.uint8)])
    # Row gather from a strided window view: one contiguous copy per record, not one per byte.
    return sliding_window_view(buf, width)[pos]


class ChainJumps:
    """Pointer-doubling tables over a 'next record' array, to list a record chain in a few numpy steps.

    `nxt[i]` is the candidate that record i chains to when `link[i]`; walking it in Python costs about
    as much as all the rest of the scan, doubling costs O(log n) vectorised gathers.
    """

    MAX_LEVEL = 12  # blocks of 4096 records: bounded memory on huge logs

    def __init__(self, nxt: np.ndarray, link: np.ndarray) -> None:
        n = int(nxt.size)
        dt = np.int32 if n < 2**31 - 1 else np.int64
        j = np.where(link, nxt, n).astype(dt)
        self.sentinel = n
        self.tables = [np.append(j, np.array([n], dtype=dt))]

    def _table(self, k: int) -> np.ndarray:
        while len(self.tables) <= k:
            t = self.tables[-1]
            self.tables.append(t[t])
        return self.tables[k]

    def path(self, start: int) -> np.ndarray:
        """`start` and the records after it while links hold; the last one is the first without a link."""
        parts = [np.array([start], dtype=self.tables[0].dtype)]
        block = parts[0]
        k = 0
        while True:
            q = self._table(k)[block]
            stop = q == self.sentinel
            if stop.any():
                parts.append(q[: int(np.argmax(stop))])
                return np.concatenate(parts).astype(np.int64)
            parts.append(q)
            if k < self.MAX_LEVEL:
                block = np.concatenate(parts) if k < self.MAX_LEVEL else q
                k += 1
            else:
                block = q


STAMP_OUTLIER_S = 2.0
"""A record stamp this far (seconds) outside what its neighbours in file order allow is an outlier."""
_HALF_WINDOW = 8


def stamp_outliers(t: np.ndarray, tol: float, half_window: int = _HALF_WINDOW) -> np.ndarray:
    """True for the stamps that break the log's own time order (same unit as `tol`).

    A log is written in time order, so a record's stamp lies between those of the records around it.
    With L the median of the `half_window` records before it and R the median of those after it, a
    record is an outlier when L <= R (its neighbours are in order) and its stamp is below L - tol or
    above R + tol: a damaged stamp (a flipped bit moves it by days or years). The medians ignore
    a few other outliers nearby. A step of the clock (set forward or back) is no outlier: around a
    backward step L > R, and a forward step leaves every record between its neighbours. At the ends
    of the file one side is missing: the stamp must then lie within tol plus the other side's
    (robust) spread of that side's median. Only records near a backward step larger than `tol` are
    examined, so a clean log costs one diff.
    """
    t = np.asarray(t)
    n = t.size
    out = np.zeros(n, dtype=bool)
    if n < 3:
        return out
    back = np.flatnonzero(np.diff(t) < -tol)
    if back.size == 0:
        return out
    k = max(1, min(half_window, n - 1))
    near = (back[:, None] + np.arange(-k, k + 2)[None, :]).reshape(-1)
    idx = _distinct_int(np.clip(near, 0, n - 1))
    offs = np.arange(1, k + 1)[None, :]
    for a in range(0, idx.size, 65536):  # bounded memory: (chunk, window) at a time
        i = idx[a : a + 65536]
        ti = t[i].astype(np.float64)
        lo_med, lo_spread, lo_ok = _side(t, i[:, None] - offs, n)
        hi_med, hi_spread, hi_ok = _side(t, i[:, None] + offs, n)
        both = lo_ok & hi_ok
        bad = both & (lo_med <= hi_med) & ((ti < lo_med - tol) | (ti > hi_med + tol))
        only_hi = ~lo_ok & hi_ok
        bad |= only_hi & (np.abs(ti - hi_med) > tol + hi_spread)
        only_lo = lo_ok & ~hi_ok
        bad |= only_lo & (np.abs(ti - lo_med) > tol + lo_spread)
        out[i] = bad
    return out


def _side(t: np.ndarray, pos: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(median, robust spread, has values) of the stamps at `pos` rows (positions outside 0..n-1 left out)."""
    valid = (pos >= 0) & (pos < n)
    vals = np.where(valid, t[np.clip(pos, 0, n - 1)].astype(np.float64), np.nan)
    srt = np.sort(vals, axis=1)  # NaN last
    cnt = valid.sum(axis=1)
    ok = cnt > 0
    c = np.maximum(cnt, 1)
    rows = np.arange(pos.shape[0])
    med = srt[rows, (c - 1) // 2]
    # spread between the second lowest and second highest value: one wild neighbour does not widen it
    lo = srt[rows, np.minimum(1, c - 1)]
    hi = srt[rows, np.maximum(c - 2, 0)]
    return med, np.where(ok, hi - lo, 0.0), ok


def _distinct_int(a: np.ndarray) -> np.ndarray:
    if a.size == 0:
        return a
    s = np.sort(a)
    return s[np.concatenate(([True], s[1:] != s[:-1]))]
