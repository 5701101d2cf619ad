"""What a flight leaves behind while it flies: the tlog and the event log, both written as they go.

The writers (and the events reader) are the logs layer's: `logs.tlog_writer.TlogWriter` and
`logs.events.EventLog` / `read_events`; this module re-exports them for the flight package.
"""

from __future__ import annotations

from pathlib import Path

from lfscan_cli.errors import FlightError
from lfscan_cli.logs.events import EventLog, read_events
from lfscan_cli.logs.tlog_writer import TlogWriter

__all__ = ["EventLog", "TlogWriter", "discard_unused_run", "open_run_folder", "read_events"]


def open_run_folder(run_dir: str | Path) -> tuple[TlogWriter, EventLog, list[Path]]:
    """Create the run folder with its tlog and event log; also returns the folders it created.

    A path that is a file, or a folder that already holds a flight.tlog, is a FlightError.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FlightError(f"{run_dir} exists and is not a folder; choose another --out")
    if (run_dir / "flight.tlog").exists():
        raise FlightError(f"{run_dir} already holds a flight (flight.tlog); choose another --out")
    created: list[Path] = []
    p = run_dir
    while not p.exists():
        created.append(p)
        p = p.parent
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FlightError(f"cannot create run folder {run_dir}: {e.strerror or e}") from None
    tlog = TlogWriter(run_dir / "flight.tlog")
    try:
        events = EventLog(run_dir / "events.jsonl")
    except BaseException:
        tlog.close()
        raise
    return tlog, events, created


def discard_unused_run(tlog: TlogWriter, events: EventLog, created: list[Path]) -> bool:
    """After a start that never reached a vehicle: remove the logs and the folders this run created.

    Nothing is removed when the tlog holds any MAVLink frame (real traffic is never deleted) or when
    a folder holds anything else. Returns True when the run folder is gone.
    """
    if tlog.records > 0:
        return False
    tlog.close()
    events.close()
    for f in (tlog.path, events.path):
        try:
            f.unlink(missing_ok=True)
        except OSError:
            return False
    for d in created:  # innermost first
        try:
            d.rmdir()
        except OSError:
            return False
    return bool(created)
