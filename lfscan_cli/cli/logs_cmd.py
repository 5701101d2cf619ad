"""`lfscan logs FILE...`: what a log holds (format, vehicles, time span, message types, damage)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, fmt, info, print_json, print_kv, print_table


def logs(
    files: Annotated[list[Path], typer.Argument(help="tlog or DataFlash .bin files.")],
    json_out: JsonOpt = False,
) -> None:
    """Show what logs hold: format, vehicles and system ids, time span, message types with
    counts and rates, damaged bytes/records and time jumps.

    \b
    Examples:
      lfscan logs flight.tlog
      lfscan logs leader.bin follower.bin --json
    """
    from lfscan_cli.logs.summary import summarize_log

    summaries = [summarize_log(f) for f in files]
    if json_out:
        print_json({"logs": [s.to_dict() for s in summaries]})
        return
    for s in summaries:
        d = s.to_dict()
        span = (
            f"{d['start_utc']} .. {d['end_utc']}"
            if d["start_utc"]
            else f"{fmt(s.t_first_s)} .. {fmt(s.t_last_s)} s since boot"
        )
        veh = "; ".join(
            f"sysid {v.sysid if v.sysid is not None else '?'}"
            + (f" {v.type}" if v.type else "")
            + (f" ({v.firmware})" if v.firmware else (f" ({v.autopilot})" if v.autopilot else ""))
            for v in s.vehicles
        )
        print_kv(
            str(s.path),
            [
                ("format", s.format),
                ("size", f"{s.size_bytes:,} bytes"),
                ("vehicles", veh or "-"),
                ("time span", span),
                ("duration", f"{s.duration_s:.1f} s"),
                ("clock", s.clock),
                *[(k.replace("_", " "), v) for k, v in s.damage.items()],
            ],
        )
        multi = any(m.instances > 1 for m in s.messages)
        print_table(
            None,
            ["sysid", "message", "count", "rate Hz", *(["instances", "Hz each"] if multi else [])],
            [
                (
                    m.sysid,
                    m.name,
                    m.count,
                    m.rate_hz,
                    *([m.instances, m.rate_hz / m.instances if m.instances > 1 else None] if multi else []),
                )
                for m in s.messages
            ],
        )
        for w in s.warnings:
            info(f"warning: {w}")


def register(app: typer.Typer) -> None:
    app.command("logs")(logs)
