"""The tlog writer: records of an 8-byte big-endian UNIX-microsecond stamp followed by one MAVLink frame.

One class for both uses:

- recording a flight as it flies (`write(frame)`: stamped now, stamps never go backwards, thread-safe:
  the relays, the follower loop and the mission thread all write to one file);
- building a log (`send(t_unix_s, msg, sysid)` encodes with pymavlink, ardupilotmega, MAVLink 2 by
  default, one encoder per sender so sequence numbers run per sender as on a real link;
  `write_frame(t_unix_s, frame)` appends an encoded frame with exactly the stamp given).

A path is opened for appending (an existing log is never truncated) and unbuffered: each record is a
single `write`, so a killed process leaves a file that pymavlink and MAVExplorer read up to the last
whole record.

    with TlogWriter(path) as w:
        w.send(t_unix_s, w.mav(1).global_position_int_encode(...), sysid=1)
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import Any, BinaryIO

from lfscan_cli.errors import LogError

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append-only tlog file shared by every sender of a flight (or of a generated log)."""

    def __init__(self, target: str | Path | BinaryIO, *, mavlink1: bool = False) -> None:
        """`target`: a path (created with its folders, appended to) or an open binary file (left open)."""
        self.path: Path | None
        if isinstance(target, str | Path):
            self.path = Path(target)
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._f: BinaryIO = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed by close()
            except OSError as e:
                raise LogError(f"cannot open flight log {self.path}: {e.strerror or e}") from None
            self._own = True
        else:
            self.path = Path(target.name) if isinstance(getattr(target, "name", None), str) else None
            self._f = target
            self._own = False
        self._mavlink1 = mavlink1
        self._mavs: dict[tuple[int, int], Any] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._last_us = 0
        self.records = 0
        """Records written so far."""

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close a file this writer opened (flush one it was given); later writes are ignored."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._own:
                self._f.close()
            else:
                self._f.flush()

    def mav(self, sysid: int, compid: int = 1) -> Any:
        """The pymavlink encoder of a sender (use its `*_encode` methods to build messages)."""
        key = (sysid, compid)
        if key not in self._mavs:
            from pymavlink.dialects.v20 import ardupilotmega as dialect

            self._mavs[key] = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return self._mavs[key]

    def send(self, t_unix_s: float, msg: Any, sysid: int, compid: int = 1) -> bytes:
        """Encode `msg` as sent by (sysid, compid) and append it stamped `t_unix_s`; returns the frame."""
        mav = self.mav(sysid, compid)
        frame = bytes(msg.pack(mav, force_mavlink1=self._mavlink1))
        mav.seq = (mav.seq + 1) % 256
        self.write_frame(t_unix_s, frame)
        return frame

    def write_frame(self, t_unix_s: float, frame: bytes) -> None:
        """Append an encoded frame with exactly the stamp `t_unix_s` (UNIX seconds)."""
        self._append(int(round(t_unix_s * 1e6)), frame, monotonic=False)

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """Record a frame as it passes, stamped `t_unix_s` (now when None).

        Stamps never go backwards within the file: several threads write, each having read its clock
        before taking the lock, so a stamp older than the last one written is raised to it.
        """
        self._append(int(round((time.time() if t_unix_s is None else t_unix_s) * 1e6)), frame, monotonic=True)

    def _append(self, us: int, frame: bytes, *, monotonic: bool) -> None:
        with self._lock:
            if self._closed:
                return
            if monotonic:
                us = max(us, self._last_us)
            self._last_us = max(us, self._last_us)
            self._f.write(_STAMP.pack(us) + frame)
            self.records += 1
