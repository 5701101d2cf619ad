"""The simulator's DataFlash (.BIN) log: lfscan's DataFlash writer with the records ArduCopter 4.5 logs.

The writer itself is `lfscan_cli.logs.dataflash_writer.DataFlashWriter` (one implementation of the
format for fixtures, benchmarks and the simulator); this module only declares the record types the
simulator writes and the firmware banner ArduPilot writes first, so `lfscan logs` names the vehicle.
"""

from __future__ import annotations

from pathlib import Path

from lfscan_cli.logs.dataflash_writer import DataFlashWriter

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

FIRMWARE_BANNER = "ArduCopter V4.5.7 (lfscan-sim)"
"""The first MSG of the log, as ArduPilot writes its firmware string (version as AUTOPILOT_VERSION)."""


def open_sim_log(path: str | Path, sysid: int, frame: str = "QUAD/X") -> DataFlashWriter:
    """Create `path` (and its folder) with every FMT declared and ArduPilot's start-of-log MSG banner."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    w = DataFlashWriter(path)
    for i, (name, fmt, labels) in enumerate(FORMATS):
        w.add_format(name, fmt, labels, type_id=0x81 + i)
    # ArduPilot's banner at log start: firmware, board, frame (what GCS and log tools show).
    for text in (FIRMWARE_BANNER, f"SITL sysid {sysid}: lfscan embedded simulator", f"Frame: {frame}"):
        w.write_row("MSG", 0, text)
    return w


__all__ = ["FIRMWARE_BANNER", "FORMATS", "DataFlashWriter", "open_sim_log"]
