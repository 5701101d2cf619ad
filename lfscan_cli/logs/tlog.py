"""Fast tlog reader: MAVLink 1/2 frames behind 8-byte big-endian UNIX-microsecond stamps.

The scanner works on the whole file as one numpy byte array:

1. every 0xFE / 0xFD byte is a frame candidate; its length byte gives where the next record must start;
2. the records are chained from candidate to candidate (a short Python walk over integer arrays);
   where the chain breaks (garbage, text, a damaged length byte) it resynchronises on the next
   candidate that chains on to two more records (or ends the file) and has a good CRC;
3. the X.25 CRC (with the message's CRC_EXTRA from pymavlink's ardupilotmega dialect) of every chained
   frame is checked at once, vectorised across frames;
4. only the wanted message ids are decoded, with `np.frombuffer`-style views on a structured dtype
   built from the message's wire format (MAVLink 2 zero-truncated payloads are padded back).

Field values are returned raw, exactly as on the wire (e.g. GLOBAL_POSITION_INT vx in cm/s, lat in
degE7); `TlogData.units` gives each field's unit as the dialect states it. Times are UNIX seconds from
the tlog stamp (when the logger received or sent the frame).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lfscan_cli.errors import LogError, LogFormatError
from lfscan_cli.logs.bytescan import STAMP_OUTLIER_S, ChainJumps, gather, read_bytes, stamp_outliers
from lfscan_cli.logs.mavlink_defs import (
    X25_TABLE,
    _x25_table16,
    crc_extra_table,
    ids_by_name,
    message_defs,
    x25_crc,
)

# Stamps outside 2001..2100 are not UNIX microseconds; used only to judge resynchronisation points.
_TS_MIN_US = 978_307_200_000_000
_TS_MAX_US = 4_102_444_800_000_000


@dataclass
class TlogStats:
    """What the scanner saw: frame counts and damage."""

    frames: int = 0
    """Frames with a good CRC (or of a message id the dialect does not know)."""
    mavlink1_frames: int = 0
    mavlink2_frames: int = 0
    signed_frames: int = 0
    damaged_bytes: int = 0
    """Bytes not part of any good record: `unchained_bytes` plus the frames that failed the CRC check
    (depends on `verify`: 'wanted' checks only the decoded types)."""
    unchained_bytes: int = 0
    """Bytes outside the record chain (garbage, text, frames with a damaged header); the same whatever
    is decoded or verified."""
    truncated_tail_bytes: int = 0
    """Bytes of an incomplete last record (the logger stopped mid-write)."""
    crc_checked: int = 0
    """Frames whose CRC was checked (all known ones, or only the decoded types: see `verify`)."""
    crc_errors: int = 0
    """Checked frames that chained correctly but failed the CRC (skipped)."""
    unknown_msgids: int = 0
    """Frames whose message id is not in the dialect (kept in counts, CRC not checkable)."""
    resyncs: int = 0
    """Times the scanner lost the record chain and searched for the next frame."""
    time_jumps: int = 0
    """Consecutive record stamps going forward by more than `time_jump_s` or back by more than `time_back_s`."""
    stamp_outliers: int = 0
    """Good frames whose stamp breaks the log's time order (a damaged stamp): left out of every series,
    count and time span (see `bytescan.stamp_outliers`)."""
    unverified_frames: int = 0
    """Frames of unknown message ids from systems that sent no frame with a checked CRC: a chance byte
    pattern or a stranger's frame cannot be told apart, so they make no vehicle and are not counted."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class TlogData:
    """Decoded messages of a tlog. `series[(sysid, name)]` maps field name -> numpy array.

    Every series has `time_unix_s` (float64, UNIX seconds of the tlog stamp) and `compid`; the other
    fields are raw wire values in the units of `units[name][field]`.
    """

    path: Path
    series: dict[tuple[int, str], dict[str, np.ndarray]]
    units: dict[str, dict[str, str]]
    counts: dict[tuple[int, str], int]
    """(sysid, message name) -> number of good frames, for every message in the log (not only decoded)."""
    first_last_unix_s: dict[tuple[int, str], tuple[float, float]]
    stats: TlogStats
    t_first_unix_s: float
    t_last_unix_s: float
    warnings: list[str] = field(default_factory=list)

    @property
    def sysids(self) -> list[int]:
        """System ids that sent at least one good frame (every system counted sent a CRC-checked one)."""
        return sorted({s for s, _ in self.counts})

    def get(self, sysid: int, name: str) -> dict[str, np.ndarray] | None:
        return self.series.get((sysid, name))


def _distinct(a: np.ndarray) -> np.ndarray:
    """Sorted distinct values (np.unique without return_* imports numpy.ma: ~90 ms at CLI start)."""
    if a.size == 0:
        return a
    s = np.sort(a)
    return s[np.concatenate(([True], s[1:] != s[:-1]))]


def _stamps(buf: np.ndarray, magic_pos: np.ndarray) -> np.ndarray:
    raw = gather(buf, magic_pos - 8, 8)
    return raw.view(">u8").reshape(-1).astype(np.int64)


def _crc_ok(
    buf: np.ndarray, start: np.ndarray, hdr: np.ndarray, plen: np.ndarray, extra: np.ndarray
) -> np.ndarray:
    """Vectorised X.25 check of many frames: start = magic position, crc over [start+1, start+hdr+plen)."""
    n = start.size
    if n == 0:
        return np.zeros(0, dtype=bool)
    span = (hdr - 1 + plen).astype(np.int64)  # bytes covered before CRC_EXTRA
    tab, tab16 = X25_TABLE, _x25_table16()
    crc = np.full(n, 0xFFFF, dtype=np.uint16)
    # An odd span: take its first byte alone, so every frame has whole 16-bit words left.
    odd = (span & 1).astype(np.int64)
    first = start + 1
    oi = np.flatnonzero(odd)
    crc[oi] = (crc[oi] >> 8) ^ tab[(crc[oi] ^ buf[first[oi]]) & 0xFF]
    words = (span - odd) // 2
    # Sorted by word count descending, the frames still active at word k are a prefix.
    # words < 2**15: a stable sort of int16 keys is a radix sort, much faster than on int64.
    order = np.argsort((-words).astype(np.int16), kind="stable")
    max_words = int(words.max())
    crc_s = crc[order]
    if max_words:
        w_sorted = words[order]
        rows = gather(buf, first[order] + odd[order], 2 * max_words)
        # column k = the k-th 16-bit word of every frame, contiguous for the loop below
        cols = np.ascontiguousarray(rows.view("<u2").T)
        active = np.searchsorted(-w_sorted, -np.arange(max_words), side="left").tolist()
        tmp = np.empty_like(crc_s)
        for k in range(max_words):
            m = active[k]
            np.bitwise_xor(crc_s[:m], cols[k, :m], out=tmp[:m])
            np.take(tab16, tmp[:m], out=crc_s[:m])
    crc = np.empty_like(crc_s)
    crc[order] = crc_s
    e = extra.astype(np.uint16)
    crc = (crc >> 8) ^ tab[(crc ^ e) & 0xFF]
    pos = start + 1 + span
    got = buf[pos].astype(np.uint16) | (buf[np.minimum(pos + 1, buf.size - 1)].astype(np.uint16) << 8)
    return got == crc


class _Scanner:
    """The candidate tables and chain walk of one file."""

    def __init__(self, buf: np.ndarray) -> None:
        self.buf = buf
        n = buf.size
        cand = np.flatnonzero((buf - np.uint8(0xFD)) <= 1)  # 0xFD or 0xFE, in one pass (uint8 wraps)
        cand = cand[(cand >= 8) & (cand + 1 < n)]
        v2 = buf[cand] == 0xFD
        plen = buf[cand + 1].astype(np.int64)
        incompat = np.where(v2, buf[np.minimum(cand + 2, n - 1)], 0)
        signed = (incompat & 1).astype(np.int64)
        flen = np.where(v2, 12 + plen + 13 * signed, 8 + plen)
        end = cand + flen
        valid = (end <= n) & ((incompat & 0xFE) == 0)
        cand, v2, plen, flen, end, signed = (a[valid] for a in (cand, v2, plen, flen, end, signed))
        self.cand, self.v2, self.plen, self.flen, self.end, self.signed = cand, v2, plen, flen, end, signed
        nxt = end + 8
        j = np.searchsorted(cand, nxt)
        jc = np.minimum(j, max(cand.size - 1, 0))
        self.link = (j < cand.size) & (cand[jc] == nxt) if cand.size else np.zeros(0, bool)
        self.nxt = jc
        self.at_eof = end == n
        extra, known = crc_extra_table()
        self._extra, self._known = extra, known

    def header_fields(self, s: np.ndarray, v2: np.ndarray):
        """(msgid, sysid, compid, header length) of the frames whose magic is at positions s."""
        buf, n = self.buf, self.buf.size

        def at(off: int) -> np.ndarray:
            return buf[np.minimum(s + off, n - 1)].astype(np.int64)

        msgid = np.where(v2, at(7) | (at(8) << 8) | (at(9) << 16), at(5))
        sysid = np.where(v2, at(5), at(3))
        compid = np.where(v2, at(6), at(4))
        hdr = np.where(v2, 10, 6)
        return msgid, sysid, compid, hdr

    def extra_of(self, msgid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inside = msgid < self._known.size
        mi = np.where(inside, msgid, 0)
        known = inside & self._known[mi]
        return self._extra[mi], known

    def _good_start(self, i: int) -> bool:
        """A resynchronisation point: plausible stamp, chains on twice (or ends the file), good CRC."""
        s = int(self.cand[i])
        if not _TS_MIN_US <= int.from_bytes(self.buf[s - 8 : s].tobytes(), "big") <= _TS_MAX_US:
            return False
        if not self.at_eof[i]:
            if not self.link[i]:
                return False
            k = self.nxt[i]
            if not (self.at_eof[k] or self.link[k]):
                return False
        b = self.buf
        mid = (int(b[s + 7]) | int(b[s + 8]) << 8 | int(b[s + 9]) << 16) if self.v2[i] else int(b[s + 5])
        hdr = 10 if self.v2[i] else 6
        extra, known = self.extra_of(np.array([mid]))
        if not known[0]:
            return bool(self.link[i])  # unknown id: trust the chain alone
        stop = s + hdr + int(self.plen[i])
        crc = x25_crc(bytes(self.buf[s + 1 : stop]))
        crc = (crc >> 8) ^ int(X25_TABLE[(crc ^ int(extra[0])) & 0xFF])
        got = int(self.buf[stop]) | (int(self.buf[stop + 1]) << 8)
        return crc == got

    def _resync(self, from_idx: int, min_pos: int) -> int | None:
        """First candidate index >= from_idx whose magic is at >= min_pos and is a good start."""
        i = max(from_idx, int(np.searchsorted(self.cand, min_pos)))
        while i < self.cand.size:
            if self._good_start(i):
                return i
            i += 1
        return None

    def walk(self) -> tuple[np.ndarray, int]:
        """Indices (into the candidate arrays) of the chained records, and the resync count."""
        if self.cand.size == 0:
            return np.zeros(0, dtype=np.int64), 0
        jumps = ChainJumps(self.nxt, self.link)
        parts: list[np.ndarray] = []
        resyncs = 0
        i = 0 if self._good_start(0) else self._resync(0, 8)
        if i is not None and int(self.cand[i]) != 8:
            resyncs += 1
        while i is not None:
            path = jumps.path(i)
            parts.append(path)
            last = int(path[-1])
            if self.at_eof[last]:
                break
            # Record `last` leads nowhere: either it or what follows is damaged. Search from just after
            # its magic; if the next good record starts inside it, record `last` itself was bogus.
            j = self._resync(last + 1, int(self.cand[last]) + 1)
            if j is not None:
                resyncs += 1
                if int(self.cand[j]) - 8 < int(self.end[last]):
                    parts[-1] = path[:-1]
            i = j
        chain = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        return np.asarray(chain, dtype=np.int64), resyncs


def read_tlog(
    path: str | Path,
    types: Iterable[str] | None = None,
    sysids: Iterable[int] | None = None,
    *,
    time_jump_s: float = 10.0,
    time_back_s: float = 0.5,
    verify: str | None = None,
) -> TlogData:
    """Read a tlog, decoding only the message `types` (names such as 'GLOBAL_POSITION_INT'; None = all).

    `sysids` limits decoded series to these system ids (counts still cover everything). Damaged frames
    are skipped and counted in `stats`. `verify` says whose CRC is checked: 'all' frames, or only the
    'wanted' ones that are decoded (default when `types` is given: every value returned is checked,
    and frames of other types are only counted, as the record chain found them).
    A stamp going back by less than `time_back_s` is records written out of order by a logger's
    threads (lfscan's own flight logs do it by a fraction of a millisecond), not a clock jump.
    Raises LogFormatError when the file holds no MAVLink frames.
    """
    path = Path(path)
    buf = read_bytes(path)
    if buf.size == 0:
        raise LogFormatError(f"{path} is empty")
    names = ids_by_name()
    defs = message_defs()
    if types is None:
        want_ids = set(defs)
    else:
        want_ids = set()
        for t in types:
            if t not in names:
                raise LogError(f"unknown MAVLink message type {t!r}")
            want_ids.add(names[t])
    want_sys = None if sysids is None else {int(s) for s in sysids}

    sc = _Scanner(buf)
    chain, resyncs = sc.walk()
    stats = TlogStats(resyncs=resyncs)
    if chain.size == 0:
        raise LogFormatError(f"{path} holds no MAVLink tlog records (not a tlog, or damaged beyond reading)")

    start = sc.cand[chain]
    v2 = sc.v2[chain]
    plen = sc.plen[chain]
    msgid, sysid, compid, hdr = sc.header_fields(start, v2)
    extra, known = sc.extra_of(msgid)
    if verify is None:
        verify = "all" if types is None else "wanted"
    if verify not in ("all", "wanted"):
        raise LogError(f"verify must be 'all' or 'wanted', not {verify!r}")
    check = known if verify == "all" else known & np.isin(msgid, list(want_ids))
    stats.crc_checked = int(check.sum())
    if check.all():
        ok = _crc_ok(buf, start, hdr, plen, extra)
    else:
        ok = np.ones(chain.size, dtype=bool)
        ok[check] = _crc_ok(buf, start[check], hdr[check], plen[check], extra[check])
    stats.crc_errors = int((~ok).sum())
    stats.unknown_msgids = int((ok & ~known).sum())
    stats.truncated_tail_bytes = int(buf.size - sc.end[chain[-1]])
    flen = sc.flen[chain] + 8
    stats.unchained_bytes = int(buf.size - flen.sum()) - stats.truncated_tail_bytes
    stats.damaged_bytes = int(buf.size - flen[ok].sum()) - stats.truncated_tail_bytes
    good = ok
    if not known.all():
        # A frame whose CRC could not be checked makes no vehicle: keep unknown ids only from systems
        # that also sent a checked frame.
        verified_sys = _distinct(sysid[ok & check])
        stranger = ok & ~known & ~np.isin(sysid, verified_sys)
        if stranger.any():
            stats.unverified_frames = int(stranger.sum())
            good = ok & ~stranger
    ts_all = _stamps(buf, start)
    out = stamp_outliers(ts_all[good], int(STAMP_OUTLIER_S * 1e6))
    if out.any():
        stats.stamp_outliers = int(out.sum())
        g_idx = np.flatnonzero(good)
        good = good.copy()
        good[g_idx[out]] = False
    stats.frames = int(good.sum())
    if stats.frames == 0:
        raise LogFormatError(f"{path} holds no MAVLink frame with a valid checksum")
    stats.mavlink2_frames = int((good & v2).sum())
    stats.mavlink1_frames = stats.frames - stats.mavlink2_frames
    stats.signed_frames = int((good & (sc.signed[chain] == 1)).sum())

    if good.all():  # the usual case: no copies
        g_start, g_msgid, g_sys, g_comp, g_plen, g_hdr = start, msgid, sysid, compid, plen, hdr
        g_ts = ts_all
    else:
        g_start, g_msgid, g_sys = start[good], msgid[good], sysid[good]
        g_comp, g_plen, g_hdr = compid[good], plen[good], hdr[good]
        g_ts = ts_all[good]
    t_s = g_ts.astype(np.float64) * 1e-6
    dts = np.diff(t_s)
    stats.time_jumps = int(((dts < -time_back_s) | (dts > time_jump_s)).sum())

    key = (g_sys << 24) | g_msgid
    uniq = _distinct(key)
    inv = np.searchsorted(uniq, key)
    cnt = np.bincount(inv, minlength=uniq.size)
    t_lo = np.full(uniq.size, np.inf)
    t_hi = np.full(uniq.size, -np.inf)
    np.minimum.at(t_lo, inv, t_s)
    np.maximum.at(t_hi, inv, t_s)
    counts: dict[tuple[int, str], int] = {}
    first_last: dict[tuple[int, str], tuple[float, float]] = {}
    for k, c, lo, hi in zip(uniq.tolist(), cnt.tolist(), t_lo.tolist(), t_hi.tolist(), strict=True):
        sid, mid = k >> 24, k & 0xFFFFFF
        name = defs[mid].name if mid in defs else f"MSGID_{mid}"
        counts[(sid, name)] = c
        first_last[(sid, name)] = (lo, hi)

    series: dict[tuple[int, str], dict[str, np.ndarray]] = {}
    units: dict[str, dict[str, str]] = {}
    present = {k & 0xFFFFFF for k in uniq.tolist()}
    for mid in sorted(want_ids & present):
        d = defs[mid]
        sel = g_msgid == mid
        if want_sys is not None:
            sel &= np.isin(g_sys, list(want_sys))
        rows = np.flatnonzero(sel)
        if rows.size == 0:
            continue
        pay = gather(buf, g_start[rows] + g_hdr[rows], d.wire_len)
        # Zero-truncated MAVLink 2 payloads (and v1 frames without extensions) end early: pad with 0.
        short = np.minimum(g_plen[rows], d.wire_len)
        cut = np.flatnonzero(short < d.wire_len)
        if cut.size:
            pay[cut[:, None], np.arange(d.wire_len)[None, :]] *= (
                np.arange(d.wire_len)[None, :] < short[cut, None]
            )
        rec = np.ascontiguousarray(pay).view(d.dtype).reshape(-1)
        sys_rows = g_sys[rows]
        for sid in _distinct(sys_rows).tolist():
            m = sys_rows == sid
            r = rec[m]
            cols: dict[str, np.ndarray] = {"time_unix_s": t_s[rows][m], "compid": g_comp[rows][m]}
            for f in d.dtype.names or ():
                cols[f] = np.ascontiguousarray(r[f])
            series[(sid, d.name)] = cols
        units[d.name] = {"time_unix_s": "s", "compid": "", **d.units}

    warnings: list[str] = []
    if stats.crc_errors or stats.damaged_bytes:
        what = "checked frames (all types)" if verify == "all" else "checked frames (the decoded types)"
        warnings.append(
            f"{path.name}: skipped {stats.unchained_bytes} bytes outside the record chain and "
            f"{stats.crc_errors} of {stats.crc_checked} {what} that failed the CRC "
            f"({stats.damaged_bytes} damaged bytes in all)"
        )
    if stats.stamp_outliers:
        warnings.append(
            f"{path.name}: left out {stats.stamp_outliers} frames whose stamps break the log's time order "
            "(damaged stamps)"
        )
    if stats.time_jumps:
        warnings.append(f"{path.name}: {stats.time_jumps} time jumps in the record stamps")
    return TlogData(
        path=path,
        series=series,
        units=units,
        counts=counts,
        first_last_unix_s=first_last,
        stats=stats,
        t_first_unix_s=float(t_s.min()),
        t_last_unix_s=float(t_s.max()),
        warnings=warnings,
    )


def is_tlog(path: str | Path) -> bool:
    """Cheap sniff: the first record looks like a stamp plus a MAVLink magic byte."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return False
    if len(head) < 10 or head[8] not in (0xFE, 0xFD):
        return False
    ts = int.from_bytes(head[:8], "big")
    return _TS_MIN_US <= ts <= _TS_MAX_US
