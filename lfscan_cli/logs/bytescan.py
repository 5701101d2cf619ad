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
