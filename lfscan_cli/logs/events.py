"""`events.jsonl`: the one writer and the one reader of a flight's event log.

One JSON object per line, each with `t_unix_s` (UNIX seconds) and `kind`. The writer appends each
line with a single unbuffered `write`, so a process killed mid-flight leaves whole lines and at most
one torn last line (a partial write at the moment of the kill). The reader tolerates exactly that:
a last line that is not a whole event is skipped and flagged (`Events.torn_last_line`); anything
wrong before the last line is real damage and a LogFormatError naming the line.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lfscan_cli.errors import LogError, LogFormatError

MAX_EVENTS_BYTES = 1 << 30
"""An events.jsonl larger than this (1 GiB) is refused before it is read: a flight writes ~100 B per
command at ~20 commands/s, so this is days of flight, not a run folder."""


class EventLog:
    """Append-only events.jsonl; thread-safe (relays, follower loop and mission thread all log)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
        except OSError as e:
            raise LogError(f"cannot open event log {self.path}: {e.strerror or e}") from None
        self._lock = threading.Lock()
        self._listeners: list[Callable[[dict[str, Any]], Any]] = []

    def add_listener(self, fn: Callable[[dict[str, Any]], Any]) -> None:
        """Call `fn(event_dict)` for every event logged (used by the CLI for progress lines)."""
        self._listeners.append(fn)

    def log(self, kind: str, t_unix_s: float | None = None, **fields: Any) -> dict[str, Any]:
        """Append one event (stamped now when `t_unix_s` is None); returns the dict written.

        Values are made JSON-safe: numpy scalars and arrays become Python numbers and lists,
        non-finite floats become null.
        """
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

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Events(list):
    """The events of one events.jsonl, in file order (a list of dicts), with what the reader skipped."""

    path: Path
    torn_last_line: bool
    """True when the last line was not a whole event (a killed writer) and was skipped."""

    def __init__(self, events: list[dict[str, Any]], path: Path, torn_last_line: bool) -> None:
        super().__init__(events)
        self.path = path
        self.torn_last_line = torn_last_line

    @property
    def warnings(self) -> list[str]:
        """A sentence per thing skipped (empty for a whole file)."""
        if self.torn_last_line:
            return [f"{self.path.name}: torn last line skipped (the flight was killed mid-write)"]
        return []


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def _parse(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """(event, '') for a whole event line, (None, why) otherwise."""
    try:
        obj = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError:
        return None, "not UTF-8 text"
    except json.JSONDecodeError as e:
        return None, f"not JSON ({e.msg})"
    except ValueError as e:
        return None, str(e)
    except RecursionError:
        return None, "JSON nested too deeply"
    if not isinstance(obj, dict):
        return None, "an event must be a JSON object"
    t = obj.get("t_unix_s")
    if not isinstance(obj.get("kind"), str):
        return None, "an event needs a string 'kind'"
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
        return None, "an event needs a number 't_unix_s'"
    return obj, ""


def read_events(path: str | Path) -> Events:
    """Every event of an events.jsonl; a torn last line is skipped and flagged, not an error.

    LogError when the file cannot be read; LogFormatError (`path:LINE: why`) for a damaged line
    before the last one, or for a file whose only line is damaged but ends with a newline.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_EVENTS_BYTES:
            raise LogFormatError(f"{path} is {size / 2**30:.1f} GiB: too large for an event log")
        data = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"no such event log: {path}") from None
    except IsADirectoryError:
        raise LogError(f"{path} is a folder, not an event log") from None
    except OSError as e:
        raise LogError(f"cannot read event log {path}: {e.strerror or e}") from None
    lines = data.split(b"\n")
    # The index of the last line with content: only that one may be torn.
    last = max((i for i, raw in enumerate(lines) if raw.strip()), default=-1)
    out: list[dict[str, Any]] = []
    torn = False
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        ev, why = _parse(raw.strip())
        if ev is not None:
            out.append(ev)
        elif i == last and i == len(lines) - 1:
            torn = True  # no newline after it: the writer died inside this line
        else:
            raise LogFormatError(f"{path}:{i + 1}: {why}")
    return Events(out, path, torn)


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
