"""MAVLink message facts (ids, CRC_EXTRA, wire layout, units) taken from pymavlink's ardupilotmega dialect.

The facts are read from pymavlink at first use rather than copied here, so a newer dialect with new
messages is picked up without code changes. Only the fast tlog scanner uses them; decoding itself is
done with numpy structured dtypes built from each message's wire format.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache

import numpy as np

# struct format char -> numpy little-endian type
_STRUCT_TO_NP = {
    "b": "i1",
    "B": "u1",
    "h": "<i2",
    "H": "<u2",
    "i": "<i4",
    "I": "<u4",
    "q": "<i8",
    "Q": "<u8",
    "f": "<f4",
    "d": "<f8",
    "c": "S1",
}


@dataclass(frozen=True)
class MsgDef:
    """Wire facts of one MAVLink message."""

    msgid: int
    name: str
    crc_extra: int
    wire_len: int
    """Full payload length in bytes including MAVLink 2 extension fields."""
    dtype: np.dtype
    """Packed little-endian structured dtype of the full payload, fields in wire order."""
    units: dict[str, str]
    """Field name -> unit as the dialect states it (e.g. 'cm/s', 'degE7', 'ms'); '' when none."""


def _dtype_from_struct(fmt: str, names: list[str]) -> np.dtype:
    tokens = re.findall(r"(\d*)([a-zA-Z?])", fmt.lstrip("<"))
    if len(tokens) != len(names):
        raise ValueError(f"format {fmt!r} does not match {len(names)} fields")
    fields: list[tuple] = []
    for (count, ch), name in zip(tokens, names, strict=True):
        n = int(count) if count else 1
        if ch == "s":
            fields.append((name, f"S{n}"))
        elif n > 1:
            fields.append((name, _STRUCT_TO_NP[ch], (n,)))
        else:
            fields.append((name, _STRUCT_TO_NP[ch]))
    return np.dtype(fields)


@cache
def message_defs() -> dict[int, MsgDef]:
    """Every message of pymavlink's v2.0 ardupilotmega dialect, by message id."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    out: dict[int, MsgDef] = {}
    for msgid, cls in dialect.mavlink_map.items():
        fmt = cls.unpacker.format
        if isinstance(fmt, bytes):
            fmt = fmt.decode()
        dt = _dtype_from_struct(fmt, list(cls.ordered_fieldnames))
        if dt.itemsize != cls.unpacker.size:  # pragma: no cover - would mean a dialect we cannot map
            continue
        units = {f: (cls.fieldunits_by_name or {}).get(f, "") or "" for f in cls.ordered_fieldnames}
        out[int(msgid)] = MsgDef(int(msgid), cls.msgname, int(cls.crc_extra), dt.itemsize, dt, units)
    return out


@cache
def ids_by_name() -> dict[str, int]:
    """Message name (e.g. 'GLOBAL_POSITION_INT') -> message id."""
    return {d.name: i for i, d in message_defs().items()}


@cache
def crc_extra_table() -> tuple[np.ndarray, np.ndarray]:
    """(crc_extra[msgid], known[msgid]) lookup arrays over the 24-bit id space used by the dialect."""
    defs = message_defs()
    size = max(defs) + 1
    extra = np.zeros(size, dtype=np.uint16)
    known = np.zeros(size, dtype=bool)
    for i, d in defs.items():
        extra[i] = d.crc_extra
        known[i] = True
    return extra, known


def _x25_table() -> np.ndarray:
    # MAVLink's byte update depends only on (crc ^ byte) & 0xff, so it folds into a 256-entry table:
    # crc' = (crc >> 8) ^ T[(crc ^ byte) & 0xff].
    tab = np.zeros(256, dtype=np.uint16)
    for v in range(256):
        tmp = (v ^ (v << 4)) & 0xFF
        tab[v] = ((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return tab


X25_TABLE = _x25_table()


@cache
def _x25_table16() -> np.ndarray:
    """Two bytes per lookup: crc' = T16[crc ^ (b0 | b1 << 8)] (the 16-bit state absorbs both bytes)."""
    x = np.arange(65536, dtype=np.uint32)
    lo = X25_TABLE[x & 0xFF].astype(np.uint32)
    return ((lo >> 8) ^ X25_TABLE[((x >> 8) ^ lo) & 0xFF]).astype(np.uint16)


def x25_crc(data: bytes, crc: int = 0xFFFF) -> int:
    """X.25 / MCRF4XX checksum as MAVLink uses it (plain Python, for single frames)."""
    tab = X25_TABLE
    for b in data:
        crc = (crc >> 8) ^ int(tab[(crc ^ b) & 0xFF])
    return crc
