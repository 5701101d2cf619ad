"""Find the leader's and the follower's velocity series in the logs a user names."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lfscan_cli.analysis.series import (
    _TLOG_MSG,
    BIN_SOURCES,
    SOURCES,
    TLOG_SOURCES,
    VehicleSeries,
    from_bin,
    from_tlog,
    tlog_vehicles,
)
from lfscan_cli.errors import AnalysisError, ConfigError, LogError, LogFormatError
from lfscan_cli.logs.dataflash import is_dataflash, read_bin
from lfscan_cli.logs.formats import log_format
from lfscan_cli.logs.tlog import read_tlog


@dataclass
class Pair:
    leader: VehicleSeries
    follower: VehicleSeries
    warnings: list[str] = field(default_factory=list)
    events_path: Path | None = None


def parse_source(source: str | None) -> tuple[str | None, str | None]:
    """'gpi' -> both gpi; 'xkf1,gpi' -> leader xkf1, follower gpi; None/'auto' -> pick per log."""
    if source is None or source == "auto":
        return None, None
    parts = [p.strip().lower() for p in source.split(",")]
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise ConfigError(f"--source takes one source or LEADER,FOLLOWER, not {source!r}")
    out: list[str | None] = []
    for p in parts:
        if p == "auto":
            out.append(None)
        elif p in SOURCES:
            out.append(p)
        else:
            raise ConfigError(f"unknown velocity source {p!r} (choose from {', '.join(SOURCES)}, auto)")
    return out[0], out[1]


def _tlog_source(requested: str | None, path: Path) -> list[str]:
    if requested is None:
        return list(TLOG_SOURCES)
    if requested not in TLOG_SOURCES:
        raise ConfigError(f"{path.name} is a tlog: source {requested!r} does not apply (use gpi or lpn)")
    return [requested]


def _bin_series(path: Path, requested: str | None, sysid: int | None, role: str) -> VehicleSeries:
    if requested is not None and requested not in BIN_SOURCES:
        raise ConfigError(f"{path.name} is a DataFlash log: source {requested!r} does not apply (use xkf1)")
    data = read_bin(path, types={"XKF1", "NKF1", "EKF1"})
    v = from_bin(data, "xkf1")
    if sysid is not None and v.sysid is not None and v.sysid != sysid:
        raise AnalysisError(f"{path.name} is from sysid {v.sysid}, not the {role} sysid {sysid} you gave")
    if sysid is not None and v.sysid is None:
        v.sysid = sysid
    return v


def _one_from_tlog(path: Path, requested: str | None, sysid: int | None, role: str) -> VehicleSeries:
    srcs = _tlog_source(requested, path)
    data = read_tlog(path, types={"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT"})
    for src in srcs:
        vs = tlog_vehicles(data, src)
        if not vs:
            continue
        if sysid is not None:
            if sysid not in vs:
                continue
            return from_tlog(data, sysid, src)
        if len(vs) > 1:
            raise AnalysisError(
                f"{path.name} holds vehicles {', '.join(map(str, vs))}: pass --{role}-sysid to pick the {role}"
            )
        return from_tlog(data, vs[0], src)
    what = " or ".join({"gpi": "GLOBAL_POSITION_INT", "lpn": "LOCAL_POSITION_NED"}[s] for s in srcs)
    if sysid is not None:
        raise AnalysisError(f"{path.name}: sysid {sysid} sends no {what} messages")
    raise AnalysisError(f"{path.name} has no velocity messages ({what})")


def _sysids_from_events(events: Path) -> tuple[int | None, int | None]:
    from lfscan_cli.logs.events import read_events

    lead = foll = None
    for e in read_events(events):
        sid = e.get("sysid")
        if not (isinstance(sid, int) and not isinstance(sid, bool) and 0 < sid < 256):
            continue  # a damaged or hand-edited event names no vehicle
        if e.get("kind") == "leader_target" and lead is None:
            lead = sid
        elif e.get("kind") == "follower_target" and foll is None:
            foll = sid
        if lead is not None and foll is not None:
            break
    return lead, foll


def load_pair(
    paths: list[Path],
    *,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
    source: str | None = None,
) -> Pair:
    """Leader and follower series from one tlog, two logs (leader first) or a flight run folder."""
    lsrc, fsrc = parse_source(source)
    if not paths:
        raise ConfigError("name a log (a tlog with both vehicles, or the leader's and the follower's logs)")
    if len(paths) > 2:
        raise ConfigError(f"give one log with both vehicles or two logs (leader, follower), not {len(paths)}")
    events_path = None
    if len(paths) == 1 and paths[0].is_dir():
        run = paths[0]
        tlog = run / "flight.tlog"
        if not tlog.exists():
            raise LogError(f"{run} is not a flight run folder (no flight.tlog)")
        ev = run / "events.jsonl"
        if ev.exists():
            events_path = ev
            el, ef = _sysids_from_events(ev)
            leader_sysid = leader_sysid if leader_sysid is not None else el
            follower_sysid = follower_sysid if follower_sysid is not None else ef
        paths = [tlog]

    warnings: list[str] = []
    if len(paths) == 1:
        path = paths[0]
        if log_format(path) == "bin":
            if not is_dataflash(path):  # a .bin by its name only
                raise LogFormatError(f"{path.name} is neither a MAVLink tlog nor a DataFlash .bin log")
            raise AnalysisError(
                f"{path.name} is a DataFlash log of one vehicle: give the leader's and the follower's logs"
            )
        if lsrc != fsrc:
            raise ConfigError("one tlog takes one --source for both vehicles")
        srcs = _tlog_source(lsrc, path)
        data = read_tlog(path, types={"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT"})
        warnings += data.warnings
        chosen = None
        for src in srcs:
            vs = tlog_vehicles(data, src)
            if len(vs) >= 2 or (leader_sysid in vs and follower_sysid in vs):
                chosen = (src, vs)
                break
        if chosen is None:
            vs_any = sorted({s for src in srcs for s in tlog_vehicles(data, src)})
            if not vs_any:
                wanted = " / ".join(_TLOG_MSG[s] for s in srcs)
                others = [s for s in TLOG_SOURCES if s not in srcs and tlog_vehicles(data, s)]
                hint = f"; it has {_TLOG_MSG[others[0]]}: use --source {others[0]}" if others else ""
                raise AnalysisError(f"{path.name} has no velocity messages ({wanted}){hint}")
            raise AnalysisError(
                f"{path.name} holds only one vehicle with velocity (sysid {', '.join(map(str, vs_any))}): "
                "latency needs the leader and the follower (give a second log)"
            )
        src, vs = chosen
        if leader_sysid is None and follower_sysid is None:
            if len(vs) != 2:
                raise AnalysisError(
                    f"{path.name} holds vehicles {', '.join(map(str, vs))}: pass --leader-sysid and --follower-sysid"
                )
            leader_sysid, follower_sysid = vs
            warnings.append(
                f"leader = sysid {leader_sysid}, follower = sysid {follower_sysid} (lower id leads)"
            )
        elif leader_sysid is None or follower_sysid is None:
            known = leader_sysid if leader_sysid is not None else follower_sysid
            if known not in vs:
                role = "leader" if leader_sysid is not None else "follower"
                raise AnalysisError(
                    f"{path.name}: no {role} sysid {known} among the vehicles with velocity "
                    f"({', '.join(map(str, vs))})"
                )
            others = [s for s in vs if s != known]
            if len(others) != 1:
                raise AnalysisError(f"{path.name} holds vehicles {', '.join(map(str, vs))}: pass both sysids")
            if leader_sysid is None:
                leader_sysid = others[0]
            else:
                follower_sysid = others[0]
        if leader_sysid == follower_sysid:
            raise ConfigError("the leader and the follower must have different system ids")
        for role, sid in (("leader", leader_sysid), ("follower", follower_sysid)):
            if sid not in vs:
                raise AnalysisError(
                    f"{path.name}: no {role} sysid {sid} among the vehicles with velocity ({', '.join(map(str, vs))})"
                )
        assert leader_sysid is not None and follower_sysid is not None
        lead = from_tlog(data, int(leader_sysid), src)
        foll = from_tlog(data, int(follower_sysid), src)
    else:
        series = []
        for path, req, sid, role in (
            (paths[0], lsrc, leader_sysid, "leader"),
            (paths[1], fsrc, follower_sysid, "follower"),
        ):
            if log_format(path) == "bin":
                series.append(_bin_series(path, req, sid, role))
            else:
                series.append(_one_from_tlog(path, req, sid, role))
        lead, foll = series
        if lead.path.resolve() == foll.path.resolve() and lead.sysid == foll.sysid:
            raise AnalysisError("the leader's and the follower's series are the same vehicle of the same log")
        for v in (lead, foll):
            warnings += v.warnings
    clocks = {lead.clock == "boot", foll.clock == "boot"}
    if clocks == {True, False}:
        who = lead if lead.clock == "boot" else foll
        raise AnalysisError(
            f"{who.path.name} has no GPS time (only boot time): it cannot be aligned with the other log's UNIX time"
        )
    if clocks == {True}:
        warnings.append(
            "neither log has GPS time: comparing boot clocks, assuming both vehicles booted together"
        )
    return Pair(lead, foll, list(dict.fromkeys(warnings)), events_path)
