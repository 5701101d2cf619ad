"""A DataFlash (.bin) log writer in ArduPilot's format, readable by pymavlink's DFReader.

Each record is 0xA3 0x95, a one-byte type and a little-endian payload packed by the FMT of that type.
The FMT records are written before the first record of each type, as ArduPilot does.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any, BinaryIO

HEAD = b"\xa3\x95"
FMT_TYPE = 0x80

_STRUCT = {
    "a": "64s",
    "b": "b",
    "B": "B",
    "h": "h",
    "H": "H",
    "i": "i",
    "I": "I",
    "f": "f",
    "d": "d",
    "n": "4s",
    "N": "16s",
    "Z": "64s",
    "c": "h",
    "C": "H",
    "e": "i",
    "E": "I",
    "L": "i",
    "M": "b",
    "q": "q",
    "Q": "Q",
}
# Scaled integer formats: the value written is round(value * factor).
_SCALE = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}

# The records the simulator writes, as in ArduCopter 4.5 (name, format, labels).
FORMATS: list[tuple[str, str, str]] = [
    ("PARM", "QNff", "TimeUS,Name,Value,Default"),
    ("MODE", "QMBB", "TimeUS,Mode,ModeNum,Rsn"),
    ("GPS", "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"),
    ("XKF1", "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    ("POS", "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
    ("BAT", "QBfffffcfB", "TimeUS,Inst,Volt,VoltR,Curr,CurrTot,EnrgTot,Temp,Res,RemPct"),
    ("ATT", "QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
    ("MAVC", "QBBBBBHffffiifBB", "TimeUS,TS,TC,SS,SC,Fr,Cmd,P1,P2,P3,P4,X,Y,Z,Res,WL"),
    ("GUIP", "QBfffbffffff", "TimeUS,Type,pX,pY,pZ,Terrain,vX,vY,vZ,aX,aY,aZ"),
    ("MSG", "QZ", "TimeUS,Message"),
    ("EV", "QB", "TimeUS,Id"),
    ("ERR", "QBB", "TimeUS,Subsys,ECode"),
]


class DataFlashWriter:
    """Append records to a .bin file; flush() makes them durable for a reader or a killed process."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._types: dict[str, tuple[int, struct.Struct, str]] = {}
        fmt_struct = struct.Struct("<BB4s16s64s")
        self._fmt_struct = fmt_struct
        # FMT describes itself first, as ArduPilot's logs start.
        self._write_fmt(FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")
        for i, (name, fmt, labels) in enumerate(FORMATS):
            self.define(name, fmt, labels, type_id=0x81 + i)

    def define(self, name: str, fmt: str, labels: str, type_id: int) -> None:
        """Declare a record type (written to the file at once)."""
        st = struct.Struct("<" + "".join(_STRUCT[c] for c in fmt))
        self._types[name] = (type_id, st, fmt)
        self._write_fmt(type_id, name, fmt, labels)

    def _write_fmt(self, type_id: int, name: str, fmt: str, labels: str) -> None:
        length = 3 + struct.calcsize("<" + "".join(_STRUCT[c] for c in fmt))
        body = self._fmt_struct.pack(type_id, length, name.encode(), fmt.encode(), labels.encode())
        self._write(HEAD + bytes([FMT_TYPE]) + body)

    def write(self, name: str, *values: float | int | str | bytes) -> None:
        """Write one record; values in the order of the labels, in physical units (scaling is applied)."""
        type_id, st, fmt = self._types[name]
        packed: list[Any] = []
        for c, v in zip(fmt, values, strict=True):
            if c in _SCALE:
                packed.append(int(round(float(v) * _SCALE[c])))
            elif c in "nNZa":
                packed.append(v.encode() if isinstance(v, str) else v)
            elif c in "fd":
                packed.append(float(v))
            else:
                packed.append(int(v))
        self._write(HEAD + bytes([type_id]) + st.pack(*packed))

    def _write(self, data: bytes) -> None:
        if self._f is not None:
            self._f.write(data)

    def flush(self) -> None:
        """Push buffered records to the file."""
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        """Flush and close; later writes are ignored."""
        if self._f is not None:
            self._f.close()
            self._f = None
