"""Clocks that only look comparable: per-instance SITL GPS time, and aligning logs by a tlog.

A tlog stamps every frame with the logger's one UNIX clock, and each vehicle's GLOBAL_POSITION_INT
carries its own boot time (`time_boot_ms`): the difference is that vehicle's boot-to-UNIX offset on
the logger's clock (plus the link delay, the same for vehicles on one link). DataFlash logs of the
same flight map boot time to UNIX by their own GPS time, which ArduPilot SITL keeps per instance;
moving each DataFlash series by (tlog offset - its own offset) puts both on the tlog's clock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lfscan_cli.analysis.intervals import quantile
from lfscan_cli.errors import AnalysisError
from lfscan_cli.logs.tlog import read_tlog


def boot_offsets_from_tlog(path: Path, sysids: list[int]) -> dict[int, float]:
    """UNIX - boot seconds of each system in a tlog, from GLOBAL_POSITION_INT.time_boot_ms."""
    d = read_tlog(path, types={"GLOBAL_POSITION_INT"}, sysids=sysids)
    out: dict[int, float] = {}
    for sid in sysids:
        g = d.get(sid, "GLOBAL_POSITION_INT")
        if g is None or g["time_boot_ms"].size < 3:
            raise AnalysisError(
                f"{Path(path).name} has no GLOBAL_POSITION_INT of sysid {sid} to align the clocks with"
            )
        out[sid] = quantile(g["time_unix_s"] - g["time_boot_ms"].astype(np.float64) * 1e-3, 0.5)
    return out


def sitl_clock_note(leader_name: str, follower_name: str, which: str) -> str:
    """The sentence that says why two logs' clocks cannot be compared."""
    return (
        f"{which} is an ArduPilot SITL DataFlash log, whose GPS time is per instance (each SITL maps "
        f"its own boot clock to a GPS base), so {leader_name} and {follower_name} do not share a clock; "
        "align them with --clock-tlog FLIGHT.tlog (a tlog of the same flight) or --offset-s"
    )
