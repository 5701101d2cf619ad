"""A small DataFlash (.bin) writer: FMT records plus data records, as ArduPilot writes them.

Used for test fixtures and by the embedded simulator. Values are given in physical units: the scaled
format characters are converted on write (`c`/`C`/`e`/`E` take the value and store value * 100,
`L` takes degrees and stores degrees * 1e7), so reading back gives the same numbers.

    with DataFlashWriter(path) as w:
        w.write_param("SYSID_THISMAV", 2)
        w.write("XKF1", TimeUS=1_000_000, C=0, VN=1.5, VE=0.0, VD=-0.2)
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any, BinaryIO

from lfscan_cli.errors import LogError

# DataFlash format char -> Python struct code (little-endian when prefixed with "<").
STRUCT_CHARS = {
    "a": "32h",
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
    # ArduPilot logs a flight mode as uint8_t; pymavlink unpacks it as int8, the same byte for modes 0..127.
    "M": "B",
    "q": "q",
    "Q": "Q",
}
_SCALE = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}

# Formats as ArduCopter 4.5 logs them (name -> (format, columns)).
ARDUCOPTER_FORMATS: dict[str, tuple[str, str]] = {
    "PARM": ("QNff", "TimeUS,Name,Value,Default"),
    "MSG": ("QZ", "TimeUS,Message"),
    "GPS": ("QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U"),
    "XKF1": ("QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "ATT": ("QccccCCCCB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF"),
    "MODE": ("QMBB", "TimeUS,Mode,ModeNum,Rsn"),
}


class DataFlashWriter:
    """Writes a DataFlash log; formats are declared on first use (from ARDUCOPTER_FORMATS) or by `add_format`."""

    def __init__(self, target: str | Path | BinaryIO) -> None:
        if isinstance(target, (str, Path)):
            self._f: BinaryIO = open(target, "wb")  # noqa: SIM115 - closed in close()
            self._own = True
        else:
            self._f = target
            self._own = False
        self._formats: dict[str, tuple[int, str, list[str], struct.Struct]] = {}
        self._next_id = 64
        self._write_fmt(0x80, 89, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")

    def __enter__(self) -> DataFlashWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._own:
            self._f.close()
        else:
            self._f.flush()

    def _write_fmt(self, type_id: int, length: int, name: str, fmt: str, columns: str) -> None:
        rec = struct.pack(
            "<BBB BB4s16s64s".replace(" ", ""),
            0xA3,
            0x95,
            0x80,
            type_id,
            length,
            name.encode(),
            fmt.encode(),
            columns.encode(),
        )
        self._f.write(rec)

    def add_format(self, name: str, fmt: str, columns: str, type_id: int | None = None) -> int:
        """Declare a message type; returns its type id. Writes the FMT record now."""
        if name in self._formats:
            return self._formats[name][0]
        if len(name) > 4 or len(fmt) > 16 or len(columns) > 64:
            raise LogError(
                f"DataFlash format {name!r} too long (name <= 4, format <= 16, columns <= 64 chars)"
            )
        cols = columns.split(",")
        if len(cols) != len(fmt) or any(ch not in STRUCT_CHARS for ch in fmt):
            raise LogError(f"DataFlash format {name!r}: {fmt!r} does not fit columns {columns!r}")
        if type_id is None:
            used = {v[0] for v in self._formats.values()}
            while self._next_id in used or self._next_id == 0x80:
                self._next_id += 1
            type_id = self._next_id
        st = struct.Struct("<" + "".join(STRUCT_CHARS[ch] for ch in fmt))
        self._formats[name] = (type_id, fmt, cols, st)
        self._write_fmt(type_id, st.size + 3, name, fmt, columns)
        return type_id

    def write(self, name: str, **values: Any) -> None:
        """Write one record; missing columns are 0 (or empty text). Values in physical units."""
        if name not in self._formats:
            if name not in ARDUCOPTER_FORMATS:
                raise LogError(f"DataFlash type {name!r} has no format; call add_format first")
            self.add_format(name, *ARDUCOPTER_FORMATS[name])
        type_id, fmt, cols, st = self._formats[name]
        unknown = set(values) - set(cols)
        if unknown:
            raise LogError(f"DataFlash type {name}: unknown columns {sorted(unknown)}")
        out: list[Any] = []
        for c, ch in zip(cols, fmt, strict=True):
            v = values.get(c, 0)
            if ch in "nNZ":
                out.append(v.encode() if isinstance(v, str) else bytes(v or b""))
            elif ch == "a":
                arr = list(v) if v else []
                out.extend((arr + [0] * 32)[:32])
            elif ch in _SCALE:
                out.append(int(round(float(v) * _SCALE[ch])))
            elif ch in "fd":
                out.append(float(v))
            else:
                out.append(int(v))
        self._f.write(bytes((0xA3, 0x95, type_id)) + st.pack(*out))

    def write_row(self, name: str, *values: Any) -> None:
        """Write one record from values in column order (all columns); see `write`."""
        if name not in self._formats and name in ARDUCOPTER_FORMATS:
            self.add_format(name, *ARDUCOPTER_FORMATS[name])
        if name not in self._formats:
            raise LogError(f"DataFlash type {name!r} has no format; call add_format first")
        cols = self._formats[name][2]
        if len(values) != len(cols):
            raise LogError(f"DataFlash type {name}: {len(values)} values for {len(cols)} columns")
        self.write(name, **dict(zip(cols, values, strict=True)))

    def flush(self) -> None:
        """Push buffered records to the file (a reader, or a killed process, then sees them)."""
        self._f.flush()

    def write_param(self, name: str, value: float, time_us: int = 0) -> None:
        self.write("PARM", TimeUS=time_us, Name=name, Value=value, Default=value)

    def write_msg(self, text: str, time_us: int = 0) -> None:
        self.write("MSG", TimeUS=time_us, Message=text)
