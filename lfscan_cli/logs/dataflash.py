"""Fast ArduPilot DataFlash (.bin) reader: FMT-driven, decoding only the wanted message types.

A record is `0xA3 0x95 type payload`, its length given by the FMT record (type 128) describing `type`.
The reader finds every FMT first, then chains the records from header to header over the whole file
(vectorised candidate tables plus a short integer walk), resynchronising after damage on the next
header that chains on to two more records. Only the wanted types are decoded, as numpy structured
views of their payload bytes.

Units: values come back in the units ArduPilot logs them, with the scaled format characters applied:
`c`/`C` (int16/uint16 * 0.01), `e`/`E` (int32/uint32 * 0.01) and `L` (int32 * 1e-7, degrees of
latitude/longitude) are returned as float64 already scaled. `TimeUS` (microseconds since boot) also
gives `time_boot_s`; `time_unix_s` follows from the GPS week and milliseconds (`GWk`, `GMS`) minus the
GPS-UTC leap seconds, or, without GPS time, equals boot time (and a warning says so).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfscan_cli.ardupilot import GPS_EPOCH_UNIX_S as GPS_EPOCH_UNIX_S  # re-exported
from lfscan_cli.ardupilot import SYSID_PARAM_NAMES, gps_to_unix_s
from lfscan_cli.errors import LogFormatError
from lfscan_cli.logs.bytescan import STAMP_OUTLIER_S, ChainJumps, gather, read_bytes, stamp_outliers

HEAD1, HEAD2, FMT_TYPE = 0xA3, 0x95, 0x80
FMT_LEN = 89

# format char -> (numpy type, scale or None)
FORMAT_CHARS: dict[str, tuple[str, float | None]] = {
    "a": ("(32,)<i2", None),
    "b": ("i1", None),
    "B": ("u1", None),
    "h": ("<i2", None),
    "H": ("<u2", None),
    "i": ("<i4", None),
    "I": ("<u4", None),
    "f": ("<f4", None),
    "d": ("<f8", None),
    "n": ("S4", None),
    "N": ("S16", None),
    "Z": ("S64", None),
    "c": ("<i2", 0.01),
    "C": ("<u2", 0.01),
    "e": ("<i4", 0.01),
    "E": ("<u4", 0.01),
    "L": ("<i4", 1e-7),
    "M": ("u1", None),
    "q": ("<i8", None),
    "Q": ("<u8", None),
}


@dataclass(frozen=True)
class DfFormat:
    """One FMT record: type id, record length (with the 3-byte header), name, format chars, columns."""

    type_id: int
    length: int
    name: str
    fmt: str
    columns: tuple[str, ...]

    def dtype(self) -> np.dtype:
        return np.dtype([(c, FORMAT_CHARS[ch][0]) for c, ch in zip(self.columns, self.fmt, strict=True)])


@dataclass
class BinStats:
    """What the reader saw."""

    records: int = 0
    formats: int = 0
    damaged_bytes: int = 0
    """Bytes outside any chained record (garbage, damaged records, a truncated tail)."""
    truncated_tail_bytes: int = 0
    """Bytes of an incomplete last record (normal when logging stopped mid-record)."""
    damaged_records: int = 0
    """Damaged stretches skipped (each holds one or more unreadable records)."""
    unknown_types: int = 0
    """Distinct record type ids met in the record chain without a FMT (those records are skipped)."""
    time_jumps: int = 0
    """Backward steps of TimeUS in the wanted series (a reboot inside the log, or damage)."""
    stamp_outliers: int = 0
    """Records whose time stamp breaks the log's time order (a damaged stamp): left out of every
    series, count and time span."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class BinData:
    """Decoded DataFlash records: `series[name]` maps column -> numpy array.

    Every series with TimeUS has `time_boot_s` (float64, seconds since boot) and `time_unix_s`
    (UNIX seconds via GPS time; boot seconds when `time_source == 'boot'`).
    """

    path: Path
    series: dict[str, dict[str, np.ndarray]]
    formats: dict[str, DfFormat]
    counts: dict[str, int]
    """Message name -> number of records in the log (every type, not only decoded ones)."""
    first_last_boot_s: dict[str, tuple[float, float]]
    stats: BinStats
    time_source: str
    """'gps' when UNIX time came from GPS week/ms, 'boot' when it fell back to boot time."""
    unix_offset_s: float | None
    """time_unix_s - time_boot_s, or None without GPS time."""
    params: dict[str, float]
    messages: list[str]
    """MSG texts (firmware banner, mode changes, ...)."""
    warnings: list[str] = field(default_factory=list)

    @property
    def sysid(self) -> int | None:
        """SYSID_THISMAV (MAV_SYSID from ArduPilot 4.7) from the logged parameters (None if absurd)."""
        for name in SYSID_PARAM_NAMES:
            v = self.params.get(name)
            if v is not None:
                return int(v) if 0 < v < 256 else None  # a damaged value (NaN, 1e30) is no sysid
        return None

    @property
    def sitl(self) -> bool:
        """Written by ArduPilot's SITL (SIM_* parameters, or 'RC Protocol: SITL'), not a real vehicle.

        SITL's GPS time is per instance: each instance maps its own boot clock to a GPS base, so two
        SITL logs (or one and a tlog) do not share a clock even when both say 'gps'. lfscan's
        embedded simulator also logs SIM_* parameters but stamps GPS time from the host's UNIX clock:
        it is not counted.
        """
        if any("lfscan embedded simulator" in m for m in self.messages) or "lfscan-sim" in (
            self.vehicle or ""
        ):
            return False
        return any(k.startswith("SIM_") for k in self.params) or any(
            m == "RC Protocol: SITL" for m in self.messages
        )

    @property
    def vehicle(self) -> str | None:
        """Firmware banner, e.g. 'ArduCopter V4.5.7 (...)'."""
        for m in self.messages:
            if m.startswith(
                ("ArduCopter", "ArduPlane", "ArduRover", "ArduSub", "APM:", "Blimp", "AntennaTracker")
            ):
                return m
        return None

    def get(self, name: str) -> dict[str, np.ndarray] | None:
        return self.series.get(name)


FMT_COLUMNS = ("Type", "Length", "Name", "Format", "Columns")


def _column_names(cols: tuple[str, ...], n: int) -> tuple[str, ...]:
    """`n` distinct column names: as given, unnamed trailing fields as `_2`..., repeats suffixed.

    pymavlink's DFReader decodes by the format chars and names what the columns name; a format with
    fewer (or repeated) names is still a readable record.
    """
    out: list[str] = []
    seen: set[str] = set()
    for i in range(n):
        c = cols[i].strip() if i < len(cols) else ""
        c = c if c and c.isprintable() else f"_{i}"
        base, k = c, 1
        while c in seen:
            k += 1
            c = f"{base}_{k}"
        seen.add(c)
        out.append(c)
    return tuple(out)


def _parse_fmts(buf: np.ndarray) -> tuple[dict[int, DfFormat], int]:
    n = buf.size
    pos = np.flatnonzero(buf[: max(n - 2, 0)] == HEAD1)
    pos = pos[(buf[pos + 1] == HEAD2) & (buf[pos + 2] == FMT_TYPE) & (pos + FMT_LEN <= n)]
    fmts: dict[int, DfFormat] = {}
    conflicts = 0
    raw = gather(buf, pos, FMT_LEN) if pos.size else np.zeros((0, FMT_LEN), np.uint8)
    for row in raw:
        b = row.tobytes()
        type_id, length = b[3], b[4]
        try:
            name = b[5:9].rstrip(b"\0").decode("ascii")
            fmt = b[9:25].rstrip(b"\0").decode("ascii")
            cols = tuple(b[25:89].rstrip(b"\0").decode("ascii").split(","))
        except UnicodeDecodeError:
            continue
        if not name or not name.isprintable() or any(ch not in FORMAT_CHARS for ch in fmt):
            continue
        if type_id == FMT_TYPE and name == "FMT" and fmt == "BBnNZ":
            # ArduCopter 3.1 and older name only 4 columns of their FMT-of-FMT ("Type,Length,Name,
            # Format"): the record layout is fixed, so take the canonical names.
            cols = FMT_COLUMNS
        cols = _column_names(cols, len(fmt))
        try:
            f = DfFormat(type_id, length, name, fmt, cols)
            if f.dtype().itemsize + 3 != length:
                continue
        except (TypeError, ValueError):
            continue
        if type_id in fmts and fmts[type_id] != f:
            conflicts += 1
            continue
        fmts[type_id] = f
    return fmts, conflicts


class _Chain:
    def __init__(self, buf: np.ndarray, lengths: np.ndarray) -> None:
        self.buf, self.lengths = buf, lengths
        self.unknown_types: set[int] = set()
        n = buf.size
        cand = np.flatnonzero(buf[: max(n - 2, 0)] == HEAD1)
        cand = cand[buf[cand + 1] == HEAD2]
        typ = buf[cand + 2].astype(np.int64)
        ln = lengths[typ]
        end = cand + ln
        valid = (ln > 0) & (end <= n)
        self.cand, self.typ, self.end = cand[valid], typ[valid], end[valid]
        j = np.searchsorted(self.cand, self.end)
        jc = np.minimum(j, max(self.cand.size - 1, 0))
        self.link = (
            (j < self.cand.size) & (self.cand[jc] == self.end) if self.cand.size else np.zeros(0, bool)
        )
        self.nxt = jc
        self.at_eof = self.end == n

    def _good(self, i: int) -> bool:
        if self.at_eof[i]:
            return True
        if not self.link[i]:
            return False
        k = self.nxt[i]
        return bool(self.at_eof[k] or self.link[k])

    def _resync(self, from_idx: int, min_pos: int) -> int | None:
        i = max(from_idx, int(np.searchsorted(self.cand, min_pos)))
        while i < self.cand.size:
            if self._good(i):
                return i
            i += 1
        return None

    def walk(self) -> tuple[np.ndarray, int]:
        if self.cand.size == 0:
            return np.zeros(0, np.int64), 0
        jumps = ChainJumps(self.nxt, self.link)
        parts: list[np.ndarray] = []
        gaps = 0
        i = 0 if self._good(0) else self._resync(0, 0)
        if i is not None and int(self.cand[i]) != 0:
            gaps += 1
        while i is not None:
            path = jumps.path(i)
            parts.append(path)
            last = int(path[-1])
            if self.at_eof[last]:
                break
            e = int(self.end[last])
            if e + 2 < self.buf.size and self.buf[e] == HEAD1 and self.buf[e + 1] == HEAD2:
                if self.lengths[self.buf[e + 2]] == 0:
                    self.unknown_types.add(int(self.buf[e + 2]))
            j = self._resync(last + 1, int(self.cand[last]) + 1)
            if j is not None:
                gaps += 1
                if int(self.cand[j]) < e:
                    parts[-1] = path[:-1]  # the record that led nowhere overlaps a good one: it was damaged
            i = j
        chain = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        return chain, gaps


def _decode(buf: np.ndarray, starts: np.ndarray, f: DfFormat) -> dict[str, np.ndarray]:
    dt = f.dtype()
    pay = gather(buf, starts + 3, dt.itemsize)
    rec = np.ascontiguousarray(pay).view(dt).reshape(-1)
    cols: dict[str, np.ndarray] = {}
    for c, ch in zip(f.columns, f.fmt, strict=True):
        scale = FORMAT_CHARS[ch][1]
        v = rec[c]
        cols[c] = v.astype(np.float64) * scale if scale is not None else np.ascontiguousarray(v)
    return cols


def _text(v: bytes) -> str:
    return v.split(b"\0", 1)[0].decode("latin-1").strip()


GPS_NAMES = ("GPS", "GPS2")


def _column_at(buf: np.ndarray, rows: np.ndarray, f: DfFormat, col: str) -> np.ndarray:
    """One column of the records starting at `rows`, as float64 (raw units, no scaling)."""
    sub, off = f.dtype().fields[col][:2]
    raw = gather(buf, rows + 3 + off, sub.itemsize)
    return np.ascontiguousarray(raw).view(sub).reshape(-1).astype(np.float64)


def _boot_clock_column(f: DfFormat) -> tuple[str, float] | None:
    """(column, seconds per unit) of the boot clock a format carries, or None.

    TimeUS (microseconds since boot, every record since ArduPilot 3.3); TimeMS (milliseconds since
    boot) as first column of the older msec logs, except in GPS records where TimeMS is GPS time of
    week and the boot clock is `T`.
    """
    if "TimeUS" in f.columns and f.fmt[f.columns.index("TimeUS")] in "QIq":
        return "TimeUS", 1e-6
    if f.name in GPS_NAMES:
        return ("T", 1e-3) if "T" in f.columns and f.fmt[f.columns.index("T")] in "Ii" else None
    if f.columns and f.columns[0] == "TimeMS" and f.fmt[0] in "Ii":
        return "TimeMS", 1e-3
    return None


def read_bin(path: str | Path, types: Iterable[str] | None = None) -> BinData:
    """Read a DataFlash log, decoding only the message `types` (e.g. {'XKF1', 'GPS'}; None = all).

    GPS, PARM and MSG are always read (time base, system id, vehicle). Damaged records are skipped and
    counted; records whose time stamp breaks the log's time order (a damaged stamp) are left out and
    counted. Every generation of the format that pymavlink's DFReader reads is read: TimeUS records
    with GPS GWk/GMS (ArduPilot 3.3+), TimeMS records with GPS Week/TimeMS/T (3.1, 3.2), records
    without a clock between GPS Week/TimeMS records (interpolated in file order, as DFReader does),
    and PX4's TIME.StartTime + GPS.GPSTime. Raises LogFormatError when the file holds no DataFlash
    records.
    """
    path = Path(path)
    buf = read_bytes(path)
    if buf.size == 0:
        raise LogFormatError(f"{path} is empty")
    text_note = None
    if _looks_like_text_log(bytes(buf[:64])):
        buf, text_note = _text_to_binary(buf, path)
    fmts, _conflicts = _parse_fmts(buf)
    if not fmts:
        raise LogFormatError(
            f"{path} holds no DataFlash FMT records (not a .bin log, or damaged beyond reading)"
        )
    lengths = np.zeros(256, dtype=np.int64)
    for t, f in fmts.items():
        lengths[t] = f.length
    ch = _Chain(buf, lengths)
    chain, gaps = ch.walk()
    if chain.size == 0:
        raise LogFormatError(f"{path} holds no readable DataFlash records")
    starts = ch.cand[chain]
    typ = ch.typ[chain]
    stats = BinStats(records=int(chain.size), formats=len(fmts), damaged_records=gaps)
    stats.truncated_tail_bytes = int(buf.size - ch.end[chain[-1]])
    stats.damaged_bytes = int(buf.size - (ch.end[chain] - starts).sum()) - stats.truncated_tail_bytes
    stats.unknown_types = len(ch.unknown_types)
    by_name = {f.name: f for f in fmts.values()}

    # Chain indices of each record type (one stable sort instead of a scan per type).
    order = np.argsort(typ.astype(np.uint8), kind="stable")  # 8-bit keys: a radix sort
    tcount_all = np.bincount(typ, minlength=256)
    bounds = np.concatenate(([0], np.cumsum(tcount_all)))
    of_type = {t: order[bounds[t] : bounds[t + 1]] for t in fmts if tcount_all[t]}

    wanted = set(by_name) if types is None else set(types)
    wanted |= {"PARM", "MSG", *GPS_NAMES}
    # The boot clock of the wanted records that carry one (NaN for the others), in file order; damaged
    # stamps are judged among these. The other types' spans come from their first and last records.
    boot = np.full(chain.size, np.nan)
    for t, idx in of_type.items():
        clk = _boot_clock_column(fmts[t])
        if clk is None:
            continue
        rows = idx if fmts[t].name in wanted else idx[[0, -1]]
        boot[rows] = _column_at(buf, starts[rows], fmts[t], clk[0]) * clk[1]
    clocked = np.flatnonzero(np.isfinite(boot))
    if clocked.size == 0 and "TIME" in by_name and "StartTime" in by_name["TIME"].columns:
        # PX4 sdlog2: a TIME record (boot microseconds) before each batch stamps what follows it.
        tf = by_name["TIME"]
        t_idx = of_type.get(tf.type_id, np.zeros(0, np.int64))
        if t_idx.size:
            st = _column_at(buf, starts[t_idx], tf, "StartTime") * 1e-6
            k = np.searchsorted(t_idx, np.arange(chain.size), side="right") - 1
            boot = np.where(k >= 0, st[np.maximum(k, 0)], np.nan)
            clocked = np.flatnonzero(np.isfinite(boot))
    keep = np.ones(chain.size, dtype=bool)
    if clocked.size:
        out = stamp_outliers(boot[clocked], STAMP_OUTLIER_S)
        if out.any():
            stats.stamp_outliers = int(out.sum())
            keep[clocked[out]] = False
            boot[clocked[out]] = np.nan
            of_type = {t: idx[keep[idx]] for t, idx in of_type.items()}
    counts = {fmts[t].name: int(idx.size) for t, idx in sorted(of_type.items()) if idx.size}
    series: dict[str, dict[str, np.ndarray]] = {}
    rec_idx: dict[str, np.ndarray] = {}
    for name in sorted(wanted & set(by_name)):
        f = by_name[name]
        idx = of_type.get(f.type_id)
        if idx is None or idx.size == 0:
            continue
        cols = _decode(buf, starts[idx], f)
        b = boot[idx]
        if np.isfinite(b).all():
            cols["time_boot_s"] = b
            stats.time_jumps += int((np.diff(b) < 0).sum())
        series[name] = cols
        rec_idx[name] = idx

    first_last: dict[str, tuple[float, float]] = {}
    for t, idx in of_type.items():
        b = boot[idx]
        b = b[np.isfinite(b)]
        if b.size:
            first_last[fmts[t].name] = (float(b.min()), float(b.max()))

    warnings: list[str] = []
    params: dict[str, float] = {}
    # A damaged FMT record can describe PARM or MSG without their usual columns: then there are none.
    parm = series.get("PARM", {})
    if "Name" in parm and "Value" in parm:
        for nm, val in zip(parm["Name"].tolist(), parm["Value"].tolist(), strict=True):
            params[_text(nm)] = float(val)
    msg = series.get("MSG", {})
    messages = [_text(m) for m in msg["Message"].tolist()] if "Message" in msg else []

    offset, source = _unix_offset(series)
    if offset is None and clocked.size == 0:
        # No boot clock at all: DFReader's interpolated clock, UNIX time between GPS fixes by file order.
        interp = _gps_interpolated(series, rec_idx, chain.size)
        if interp is not None:
            t0 = float(interp[0])
            for name, cols in series.items():
                cols["time_unix_s"] = interp[rec_idx[name]]
                cols["time_boot_s"] = cols["time_unix_s"] - t0
            for t, idx in of_type.items():
                if idx.size:
                    first_last[fmts[t].name] = (float(interp[idx].min() - t0), float(interp[idx].max() - t0))
            offset, source = t0, "gps"
            warnings.append(
                f"{path.name}: its records carry no clock; times are interpolated between GPS fixes "
                "in file order (as pymavlink does)"
            )
    if offset is None:
        warnings.append(f"{path.name}: no GPS time in the log; times are seconds since boot, not UNIX time")
    for cols in series.values():
        if "time_boot_s" in cols and "time_unix_s" not in cols:
            cols["time_unix_s"] = cols["time_boot_s"] + (offset if offset is not None else 0.0)
    if text_note:
        warnings.append(text_note)
    if stats.damaged_records:
        warnings.append(
            f"{path.name}: skipped {stats.damaged_bytes} damaged bytes in {stats.damaged_records} stretch(es)"
        )
    if stats.stamp_outliers:
        warnings.append(
            f"{path.name}: left out {stats.stamp_outliers} records whose time stamps break the log's time "
            "order (damaged stamps" + ("" if types is None else "; judged among the decoded types") + ")"
        )
    if stats.time_jumps:
        warnings.append(f"{path.name}: boot time steps backwards {stats.time_jumps} times")
    return BinData(
        path=path,
        series=series,
        formats=by_name,
        counts=counts,
        first_last_boot_s=first_last,
        stats=stats,
        time_source=source,
        unix_offset_s=offset,
        params=params,
        messages=messages,
        warnings=warnings,
    )


def _gps_fix_times(gps: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """(selected rows, UNIX s) of the GPS records with a valid GPS time, preferring 3D fixes.

    Modern logs name GPS time GWk/GMS; ArduPilot 3.2 and older Week/TimeMS; PX4 GPSTime (UNIX us).
    """
    if "GWk" in gps and "GMS" in gps:
        wk, ms = gps["GWk"], gps["GMS"]
    elif "Week" in gps and "TimeMS" in gps:
        wk, ms = gps["Week"], gps["TimeMS"]
    elif "GPSTime" in gps:
        t = gps["GPSTime"].astype(np.float64) * 1e-6
        ok = t > 1e9  # after 2001: a fix, not the zero of no fix
        return (np.flatnonzero(ok), t[ok]) if ok.any() else None
    else:
        return None
    ok = (wk > 0) & (ms >= 0) & (ms < 604_800_000)
    if "I" in gps:
        ok &= gps["I"] == 0
    if "Status" in gps and (ok & (gps["Status"] >= 3)).any():
        ok &= gps["Status"] >= 3
    if not ok.any():
        return None
    rows = np.flatnonzero(ok)
    return rows, gps_to_unix_s(wk[rows], ms[rows])


def _unix_offset(series: dict[str, dict[str, np.ndarray]]) -> tuple[float | None, str]:
    """Median (UNIX - boot) seconds over the GPS records with a valid GPS time and a boot clock."""
    gps = series.get("GPS")
    if gps is None or "time_boot_s" not in gps:
        return None, "boot"
    fix = _gps_fix_times(gps)
    if fix is None:
        return None, "boot"
    rows, unix = fix
    off = np.sort(unix - gps["time_boot_s"][rows])
    # middle element(s) by hand: np.median imports numpy.ma, a noticeable share of a CLI run
    mid = off.size // 2
    return float(off[mid] if off.size % 2 else 0.5 * (off[mid - 1] + off[mid])), "gps"


def _gps_interpolated(
    series: dict[str, dict[str, np.ndarray]], rec_idx: dict[str, np.ndarray], n_records: int
) -> np.ndarray | None:
    """UNIX time of every record, linear in file position between GPS fixes (None without two fixes)."""
    gps = series.get("GPS")
    if gps is None:
        return None
    fix = _gps_fix_times(gps)
    if fix is None or fix[0].size < 2:
        return None
    rows, unix = fix
    pos = rec_idx["GPS"][rows].astype(np.float64)
    order = np.argsort(pos, kind="stable")
    pos, unix = pos[order], unix[order]
    if pos[-1] <= pos[0]:
        return None
    x = np.arange(n_records, dtype=np.float64)
    t = np.interp(x, pos, unix)
    # Before the first and after the last fix: extrapolate at the mean record rate between fixes.
    rate = (unix[-1] - unix[0]) / (pos[-1] - pos[0])
    t = np.where(x < pos[0], unix[0] + (x - pos[0]) * rate, t)
    return np.where(x > pos[-1], unix[-1] + (x - pos[-1]) * rate, t)


def _looks_like_text_log(head: bytes) -> bool:
    """A DataFlash text log (what Mission Planner and pymavlink's DFReader_text read) starts with FMT lines."""
    return head.lstrip(b"\xef\xbb\xbf").startswith(b"FMT, ")


_SCALE_CHARS = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}


def _text_to_binary(buf: np.ndarray, path: Path) -> tuple[np.ndarray, str | None]:
    """The records of a DataFlash text log (`NAME, v1, v2, ...` lines, values in physical units) as
    the binary records they stand for, so one reader serves both; a note on unreadable lines."""
    import struct

    from lfscan_cli.logs.dataflash_writer import STRUCT_CHARS

    text = bytes(buf).decode("utf-8", errors="replace")
    formats: dict[str, tuple[int, str, struct.Struct]] = {}
    out = bytearray()
    bad = 0
    for line in text.splitlines():
        el = line.rstrip().split(", ")
        if len(el) < 2:
            continue
        if el[0] == "FMT":
            try:
                tid, name, fmt = int(el[1]), el[3], el[4]
                cols = ",".join(el[5:]) if len(el) > 5 else ""
                st = struct.Struct("<" + "".join(STRUCT_CHARS[c] for c in fmt))
                if not 0 <= tid < 256 or len(name) > 4 or len(fmt) > 16:
                    raise ValueError(name)
            except (ValueError, IndexError, KeyError, struct.error):
                bad += 1
                continue
            if name == "FMT":
                continue  # the FMT-of-FMT is fixed
            formats[name] = (tid, fmt, st)
            out += struct.pack(
                "<BBBBB4s16s64s", HEAD1, HEAD2, FMT_TYPE, tid, st.size + 3, name.encode(), fmt.encode(),
                cols.encode()[:64],
            )  # fmt: skip
            continue
        f = formats.get(el[0])
        if f is None:
            bad += 1
            continue
        tid, fmt, st = f
        vals = el[1:]
        if len(vals) > len(fmt) and fmt and fmt[-1] in "NZ":
            vals = [*vals[: len(fmt) - 1], ", ".join(vals[len(fmt) - 1 :])]  # a text column with ", " in it
        if len(vals) != len(fmt) or "a" in fmt:
            bad += 1
            continue
        try:
            row = []
            for c, v in zip(fmt, vals, strict=True):
                if c in "nNZ":
                    row.append(v.encode("utf-8"))
                elif c in _SCALE_CHARS:
                    row.append(int(round(float(v) * _SCALE_CHARS[c])))
                elif c in "fd":
                    row.append(float(v))
                else:
                    row.append(int(float(v)) if ("." in v or "e" in v.lower()) else int(v))
            out += bytes((HEAD1, HEAD2, tid)) + st.pack(*row)
        except (ValueError, OverflowError, struct.error):
            bad += 1
    fmt_of_fmt = struct.pack(
        "<BBBBB4s16s64s",
        HEAD1,
        HEAD2,
        FMT_TYPE,
        FMT_TYPE,
        FMT_LEN,
        b"FMT",
        b"BBnNZ",
        b"Type,Length,Name,Format,Columns",
    )
    note = f"{path.name}: a DataFlash text log" + (f"; {bad} unreadable lines skipped" if bad else "")
    return np.frombuffer(bytes(fmt_of_fmt + out), dtype=np.uint8), note


def is_dataflash(path: str | Path) -> bool:
    """Cheap sniff: the file starts with a DataFlash header (ArduPilot logs start with FMT records)."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError:
        return False
    return (len(head) >= 3 and head[0] == HEAD1 and head[1] == HEAD2) or _looks_like_text_log(head)
