"""The run folder of a flight, orbit or rtl: one check, one lifecycle.

`check_out_folder()` is the one check (before anything connects): a path that is a file, or a folder
that is not empty, is refused unless `force` (which replaces the previous flight's files, nothing
else). `RunFolder` creates the folder and opens `flight.tlog` and `events.jsonl`; when it closes
without a single MAVLink frame recorded (no vehicle ever answered) it removes what it created, so a
failed start leaves nothing behind; real traffic is never deleted.

Writes to the logs never stop a flight: a failing write (disk full, a removed USB stick) is counted,
announced once as a `log_write_failed` event to the listeners, and the flight goes on (the safety
path, RTL and landing, does not depend on the logs).
"""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lfscan_cli.errors import ConfigError, FlightError, LfscanError
from lfscan_cli.logs.events import EventLog
from lfscan_cli.logs.tlog_writer import TlogWriter

FLIGHT_FILES = ("flight.tlog", "events.jsonl", "summary.json", "coverage.npz", "beams.csv")
"""The files a flight writes into its run folder (replaced by --force: a previous flight's beams.csv
would otherwise be appended to)."""
FLIGHT_DIRS = ("sim-logs", "sitl")
"""The folders it writes there (the embedded simulator's logs, the SITL instances)."""


def check_out_folder(path: str | Path, *, option: str = "--out", force: bool = False) -> None:
    """ConfigError (one line, naming `option`) for a path that is a file or a non-empty folder (unless `force`)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {p} exists and is not a folder; choose another folder")
    if p.is_dir() and not force:
        try:
            names = sorted(x.name for x in p.iterdir())
        except OSError as e:
            raise ConfigError(f"{option} {p}: cannot read the folder ({e.strerror or e})") from None
        if names:
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise ConfigError(
                f"{option} {p} is not empty ({shown}): choose a new folder, or pass --force to replace "
                "a previous flight's files there"
            )


class LogGuard:
    """Counts failed log writes; the first one is announced (listeners get a `log_write_failed` event)."""

    def __init__(self) -> None:
        self.failures = 0
        self.first_error: str | None = None
        self._lock = threading.Lock()
        self._listeners: list[Callable[[dict[str, Any]], Any]] = []

    def failed(self, what: str, err: OSError) -> None:
        with self._lock:
            self.failures += 1
            first = self.first_error is None
            if first:
                self.first_error = f"{what}: {err.strerror or err}"
        if first:
            ev = {"kind": "log_write_failed", "what": what, "reason": self.first_error}
            for fn in self._listeners:
                try:
                    fn(ev)
                except Exception:  # noqa: BLE001 - a display hook must not break the flight
                    pass


class GuardedTlog:
    """A TlogWriter whose failed writes are counted by the guard instead of raised."""

    def __init__(self, tlog: TlogWriter, guard: LogGuard) -> None:
        self._tlog = tlog
        self._guard = guard
        self.path = tlog.path

    @property
    def records(self) -> int:
        return self._tlog.records

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        try:
            self._tlog.write(frame, t_unix_s)
        except OSError as e:
            self._guard.failed("flight.tlog", e)

    def close(self) -> None:
        try:
            self._tlog.close()
        except OSError as e:
            self._guard.failed("flight.tlog", e)


class GuardedEvents:
    """An EventLog whose failed writes are counted by the guard; listeners still get every event."""

    def __init__(self, events: EventLog, guard: LogGuard) -> None:
        self._events = events
        self._guard = guard
        self.path = events.path
        self._listeners: list[Callable[[dict[str, Any]], Any]] = []

    def add_listener(self, fn: Callable[[dict[str, Any]], Any]) -> None:
        self._events.add_listener(fn)
        self._listeners.append(fn)
        self._guard._listeners.append(fn)

    def log(self, kind: str, t_unix_s: float | None = None, **fields: Any) -> dict[str, Any]:
        try:
            return self._events.log(kind, t_unix_s, **fields)
        except OSError as e:
            self._guard.failed("events.jsonl", e)
            import time

            ev = {"t_unix_s": time.time() if t_unix_s is None else t_unix_s, "kind": kind, **fields}
            for fn in self._listeners:
                try:
                    fn(ev)
                except Exception:  # noqa: BLE001
                    pass
            return ev

    def close(self) -> None:
        try:
            self._events.close()
        except OSError as e:
            self._guard.failed("events.jsonl", e)


class RunFolder:
    """A run folder with its tlog and event log open; a context manager (see the module docstring).

    `open()` (or `with`) checks the folder with `check_out_folder` unless `checked`, creates it and
    opens both logs. `close()` closes them and, when no frame was recorded, removes what was created.
    """

    def __init__(self, path: str | Path, *, force: bool = False, option: str = "--out") -> None:
        self.path = Path(path)
        self.force = force
        self.option = option
        self.guard = LogGuard()
        self.tlog: GuardedTlog | None = None
        self.events: GuardedEvents | None = None
        self._created: list[Path] = []
        self._open = False

    def __enter__(self) -> RunFolder:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def open(self) -> RunFolder:
        if self._open:
            return self
        try:
            check_out_folder(self.path, option=self.option, force=self.force)
        except ConfigError as e:
            raise FlightError(str(e)) from None
        if self.force and self.path.is_dir():
            self._clear_previous()
        p = self.path
        while not p.exists():
            self._created.append(p)
            p = p.parent
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise FlightError(f"cannot create run folder {self.path}: {e.strerror or e}") from None
        try:
            self.tlog = GuardedTlog(TlogWriter(self.path / "flight.tlog"), self.guard)
            self.events = GuardedEvents(EventLog(self.path / "events.jsonl"), self.guard)
        except LfscanError as e:
            if self.tlog is not None:
                self.tlog.close()
            self._remove_created()
            raise FlightError(str(e)) from None
        self._open = True
        return self

    @property
    def used(self) -> bool:
        """Whether any MAVLink frame was recorded (a vehicle answered)."""
        return self.tlog is not None and self.tlog.records > 0

    def close(self) -> None:
        """Close both logs; a folder that recorded nothing is removed (only what this run created)."""
        if not self._open:
            return
        self._open = False
        assert self.tlog is not None and self.events is not None
        self.events.close()
        self.tlog.close()
        if not self.used:
            for name in FLIGHT_FILES:
                try:
                    (self.path / name).unlink(missing_ok=True)
                except OSError:
                    return
            for d in FLIGHT_DIRS:
                shutil.rmtree(self.path / d, ignore_errors=True)
            self._remove_created()

    def _clear_previous(self) -> None:
        for name in FLIGHT_FILES:
            try:
                (self.path / name).unlink(missing_ok=True)
            except OSError as e:
                raise FlightError(f"--force: cannot remove {self.path / name}: {e.strerror or e}") from None
        for d in FLIGHT_DIRS:
            shutil.rmtree(self.path / d, ignore_errors=True)

    def _remove_created(self) -> None:
        for d in self._created:  # innermost first; a folder holding anything else stays
            try:
                d.rmdir()
            except OSError:
                return
        self._created = []


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists on this computer."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OSError, ValueError, OverflowError):
        return False
    return True
