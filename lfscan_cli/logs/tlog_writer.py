"""A tlog writer: records of an 8-byte big-endian UNIX-microsecond stamp followed by one MAVLink frame.

Frames are encoded with pymavlink (ardupilotmega, MAVLink 2 by default), one encoder per system id so
sequence numbers run per sender as on a real link.

    with TlogWriter(path) as w:
        w.send(t_unix_s, sysid=1, msg=w.mav(1).global_position_int_encode(...))
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any, BinaryIO


class TlogWriter:
    """Appends MAVLink messages with their stamps to a tlog file."""

    def __init__(self, target: str | Path | BinaryIO, *, mavlink1: bool = False) -> None:
        if isinstance(target, (str, Path)):
            self._f: BinaryIO = open(target, "wb")  # noqa: SIM115 - closed in close()
            self._own = True
        else:
            self._f = target
            self._own = False
        self._mavlink1 = mavlink1
        self._mavs: dict[tuple[int, int], Any] = {}

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._own:
            self._f.close()
        else:
            self._f.flush()

    def mav(self, sysid: int, compid: int = 1) -> Any:
        """The pymavlink encoder of a sender (use its `*_encode` methods to build messages)."""
        key = (sysid, compid)
        if key not in self._mavs:
            from pymavlink.dialects.v20 import ardupilotmega as dialect

            m = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            self._mavs[key] = m
        return self._mavs[key]

    def send(self, t_unix_s: float, msg: Any, sysid: int, compid: int = 1) -> bytes:
        """Encode `msg` as sent by (sysid, compid) and append it stamped `t_unix_s`; returns the frame."""
        mav = self.mav(sysid, compid)
        frame = bytes(msg.pack(mav, force_mavlink1=self._mavlink1))
        mav.seq = (mav.seq + 1) % 256
        self.write_frame(t_unix_s, frame)
        return frame

    def write_frame(self, t_unix_s: float, frame: bytes) -> None:
        """Append an already encoded frame (e.g. one relayed from a link)."""
        self._f.write(struct.pack(">Q", int(round(t_unix_s * 1e6))) + frame)
