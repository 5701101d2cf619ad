"""What a flight leaves behind while it flies: the tlog and the event log, both written as they go.

`TlogWriter` appends standard tlog records (8-byte big-endian UNIX microseconds, then one raw MAVLink
frame) and `EventLog` appends one JSON object per line. Both write each record with a single
unbuffered `write` so a killed process leaves a file that pymavlink and MAVExplorer read up to the
last whole record. Both are thread-safe: the relays (one thread per vehicle), the follower loop and
the mission thread all write to them.
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
from pathlib import Path
from typing import Any

from lfscan_cli.errors import FlightError

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append-only tlog file shared by every vehicle of a flight."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._f = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
        except OSError as e:
            raise FlightError(f"cannot open flight log {self.path}: {e.strerror or e}") from None
        self._lock = threading.Lock()
        self.records = 0

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """Record one MAVLink frame stamped `t_unix_s` (UNIX seconds; now when None)."""
        us = int((time.time() if t_unix_s is None else t_unix_s) * 1e6)
        rec = _STAMP.pack(us) + frame
        with self._lock:
            if self._f.closed:
                return
            self._f.write(rec)
            self.records += 1

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


class EventLog:
    """`events.jsonl`: one JSON object per line, each with `t_unix_s` and `kind`, flushed per line."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._f = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
        except OSError as e:
            raise FlightError(f"cannot open event log {self.path}: {e.strerror or e}") from None
        self._lock = threading.Lock()
        self._listeners: list[Any] = []

    def add_listener(self, fn: Any) -> None:
        """Call `fn(event_dict)` for every event logged (used by the CLI for progress lines)."""
        self._listeners.append(fn)

    def log(self, kind: str, t_unix_s: float | None = None, **fields: Any) -> dict[str, Any]:
        """Append one event; returns the dict written."""
        ev: dict[str, Any] = {"t_unix_s": time.time() if t_unix_s is None else float(t_unix_s), "kind": kind}
        ev.update({k: _plain(v) for k, v in fields.items()})
        line = (json.dumps(ev, allow_nan=False, default=str) + "\n").encode("utf-8")
        with self._lock:
            if not self._f.closed:
                self._f.write(line)
        for fn in self._listeners:
            try:
                fn(ev)
            except Exception:  # noqa: BLE001 - a display hook must not break the flight
                pass
        return ev

    def close(self) -> None:
        with self._lock:
            if not self._f.closed:
                self._f.close()


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """All whole lines of an events.jsonl (a torn last line from a killed process is skipped)."""
    out: list[dict[str, Any]] = []
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise FlightError(f"cannot read event log {path}: {e.strerror or e}") from None
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _plain(v: Any) -> Any:
    """JSON-safe value: numpy scalars/arrays to Python, non-finite floats to None."""
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v
