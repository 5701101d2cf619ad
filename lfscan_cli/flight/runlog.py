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
        self._last_us = 0

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """Record one MAVLink frame stamped `t_unix_s` (UNIX seconds; now when None).

        Stamps never go backwards within the file: several threads write, each having read its clock
        before taking the lock, so a stamp older than the last one written is raised to it.
        """
        with self._lock:
            if self._f.closed:
                return
            us = max(int((time.time() if t_unix_s is None else t_unix_s) * 1e6), self._last_us)
            self._last_us = us
            self._f.write(_STAMP.pack(us) + frame)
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


def open_run_folder(run_dir: str | Path) -> tuple[TlogWriter, EventLog, list[Path]]:
    """Create the run folder with its tlog and event log; also returns the folders it created.

    A path that is a file, or a folder that already holds a flight.tlog, is a FlightError.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FlightError(f"{run_dir} exists and is not a folder; choose another --out")
    if (run_dir / "flight.tlog").exists():
        raise FlightError(f"{run_dir} already holds a flight (flight.tlog); choose another --out")
    created: list[Path] = []
    p = run_dir
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FlightError(f"cannot create run folder {run_dir}: {e.strerror or e}") from None
    tlog = TlogWriter(run_dir / "flight.tlog")
    try:
        events = EventLog(run_dir / "events.jsonl")
    except BaseException:
        tlog.close()
        raise
    return tlog, events, created


def discard_unused_run(tlog: TlogWriter, events: EventLog, created: list[Path]) -> bool:
    """After a start that never reached a vehicle: remove the logs and the folders this run created.

    Nothing is removed when the tlog holds any MAVLink frame (real traffic is never deleted) or when
    a folder holds anything else. Returns True when the run folder is gone.
    """
    if tlog.records > 0:
        return False
    tlog.close()
    events.close()
    for f in (tlog.path, events.path):
        try:
            f.unlink(missing_ok=True)
        except OSError:
            return False
    for d in created:  # innermost first
        try:
            d.rmdir()
        except OSError:
            return False
    return bool(created)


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
