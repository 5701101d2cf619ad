"""Synthetic DataFlash logs of older generations, written byte by byte (not with lfscan's writer).

Each generation is one of the time models pymavlink's DFReader knows:

- 'ac31': ArduCopter 3.1 (2014): the FMT-of-FMT names 4 columns for its 5 format chars; records
  stamped `TimeMS` (boot ms); GPS carries `TimeMS`/`Week` (GPS time) and `T` (boot ms).
- 'ac32': ArduCopter 3.2: the same msec clock with a whole FMT-of-FMT and EKF1 velocities.
- 'gpsonly': records without any time column; GPS `TimeMS`/`Week` only (DFReader interpolates).
- 'px4': PX4's sdlog2 .bin: TIME.StartTime (boot us) before each batch, GPS.GPSTime (UNIX us).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from lfscan_cli.logs.dataflash import GPS_EPOCH_UNIX_S

_ST = {"b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f", "d": "d", "n": "4s",
       "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I", "L": "i", "M": "B", "q": "q",
       "Q": "Q"}  # fmt: skip
START_UNIX_S = 1_413_680_662.0  # 2014-10-19 01:04:22 UTC
LEAP_2014_S = 16


class _Raw:
    def __init__(self, fmt_columns: str = "Type,Length,Name,Format,Columns") -> None:
        self.out = bytearray()
        self.fmts: dict[str, tuple[int, struct.Struct]] = {}
        self._fmt(0x80, 89, "FMT", "BBnNZ", fmt_columns)

    def _fmt(self, tid: int, length: int, name: str, fmt: str, cols: str) -> None:
        self.out += struct.pack("<BBBBB4s16s64s", 0xA3, 0x95, 0x80, tid, length, name.encode(), fmt.encode(),
                                cols.encode())  # fmt: skip

    def add(self, tid: int, name: str, fmt: str, cols: str) -> None:
        st = struct.Struct("<" + "".join(_ST[c] for c in fmt))
        self.fmts[name] = (tid, st)
        self._fmt(tid, st.size + 3, name, fmt, cols)

    def rec(self, name: str, *values) -> None:
        tid, st = self.fmts[name]
        self.out += bytes((0xA3, 0x95, tid)) + st.pack(*values)


def _gps_week_ms(unix_s: float, leap_s: int) -> tuple[int, int]:
    g = unix_s - GPS_EPOCH_UNIX_S + leap_s
    week = int(g // 604800)
    return week, int(round((g - week * 604800) * 1000))


def write_old_bin(path: Path, generation: str, *, seconds: float = 30.0, boot_s: float = 40.0) -> Path:
    """A log of `generation` whose first GPS fix is at START_UNIX_S, `boot_s` after boot."""
    t_boot = np.arange(boot_s, boot_s + seconds, 0.1)  # 10 Hz records, boot seconds
    vel = np.stack([np.sin(t_boot / 3.0), np.cos(t_boot / 5.0), 0.1 * np.sin(t_boot)], axis=1)
    unix0 = START_UNIX_S - boot_s
    if generation in ("ac31", "ac32"):
        r = _Raw("Type,Length,Name,Format" if generation == "ac31" else "Type,Length,Name,Format,Columns")
        r.add(129, "PARM", "Nf", "Name,Value")
        r.add(130, "GPS", "BIHBcLLeeEefI", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T")
        r.add(131, "IMU", "Iffffff", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
        r.add(132, "MSG", "Z", "Message")
        r.add(133, "EKF1", "IccCffffffccc", "TimeMS,Roll,Pitch,Yaw,VN,VE,VD,PN,PE,PD,GX,GY,GZ")
        r.rec(
            "MSG",
            b"ArduCopter V3.1.5 (3c57e771)" if generation == "ac31" else b"ArduCopter V3.2.1 (36b405fb)",
        )
        r.rec("PARM", b"SYSID_THISMAV", 3.0)
        for k, tb in enumerate(t_boot):
            ms = int(round(tb * 1000))
            r.rec("IMU", ms, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8)
            r.rec("EKF1", ms, 0, 0, 0, *map(float, vel[k]), 0.0, 0.0, -5.0, 0, 0, 0)
            if k % 2 == 0:
                wk, gms = _gps_week_ms(unix0 + tb, LEAP_2014_S)
                r.rec("GPS", 3, gms, wk, 9, 120, 470000000, 150000000, 500, 50000, 100, 0, 0.0, ms)
        Path(path).write_bytes(bytes(r.out))
    elif generation == "gpsonly":
        r = _Raw()
        r.add(129, "PARM", "Nf", "Name,Value")
        r.add(130, "GPS", "BIHBcLLeeEe", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs")
        r.add(131, "ATT", "cccc", "Roll,Pitch,Yaw,Cnt")
        r.rec("PARM", b"SYSID_THISMAV", 1.0)
        for k, tb in enumerate(t_boot):
            r.rec("ATT", k, 0, 0, k % 1000)
            if k % 5 == 0:
                wk, gms = _gps_week_ms(unix0 + tb, LEAP_2014_S)
                r.rec("GPS", 3, gms, wk, 9, 120, 470000000, 150000000, 500, 50000, 100, 0)
        Path(path).write_bytes(bytes(r.out))
    elif generation == "px4":
        r = _Raw()
        r.add(129, "TIME", "Q", "StartTime")
        r.add(
            130, "GPS", "QBffLLfffffBHHH", "GPSTime,Fix,EPH,EPV,Lat,Lon,Alt,VelN,VelE,VelD,Cog,nSat,SNR,N,J"
        )
        r.add(131, "ATT", "ffffff", "Roll,Pitch,Yaw,RollRate,PitchRate,YawRate")
        for k, tb in enumerate(t_boot):
            r.rec("TIME", int(round(tb * 1e6)))
            r.rec("ATT", 0.0, 0.0, float(k), 0.0, 0.0, 0.0)
            if k % 2 == 0:
                r.rec("GPS", int(round((unix0 + tb) * 1e6)), 3, 1.0, 1.0, 470000000, 150000000, 500.0,
                      *map(float, vel[k]), 0.0, 9, 0, 0, 0)  # fmt: skip
        Path(path).write_bytes(bytes(r.out))
    else:
        raise ValueError(generation)
    return Path(path)
