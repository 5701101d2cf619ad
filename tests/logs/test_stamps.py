"""Damaged record stamps are outliers (counted, left out); unverifiable frames make no vehicle."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.logs.bytescan import stamp_outliers
from lfscan_cli.logs.dataflash import read_bin
from lfscan_cli.logs.mavlink_defs import message_defs
from lfscan_cli.logs.summary import summarize_log
from lfscan_cli.logs.tlog import read_tlog
from tests.logs.synth import T0_UNIX_S, make_pair, write_bin, write_pair_tlog


def test_outliers_are_spikes_not_steps() -> None:
    t = np.arange(100, dtype=np.float64)
    assert not stamp_outliers(t, 2.0).any()
    spiky = t.copy()
    spiky[[0, 40, 41, 99]] += [1e9, 3e8, 3e8, -1e6]  # years away; two in a row; the last one back
    assert np.flatnonzero(stamp_outliers(spiky, 2.0)).tolist() == [0, 40, 41, 99]
    step = np.concatenate([t, t[-1] + 86400 + t, t[-1] - 3600 + t])  # a day forward, an hour back
    assert not stamp_outliers(step, 2.0).any()
    race = t.copy()
    race[[10, 11]] = race[[11, 10]]  # two writers' records swapped: 1 s apart, not damage
    assert not stamp_outliers(race, 2.0).any()


def _record_offsets(raw: bytes) -> list[tuple[int, int, int]]:
    """(offset, sysid, msgid) of every record of a clean tlog."""
    out, i = [], 0
    while i < len(raw):
        if raw[i + 8] == 0xFD:
            sid, mid, flen = raw[i + 13], raw[i + 15] | raw[i + 16] << 8, 12 + raw[i + 9]
        else:
            sid, mid, flen = raw[i + 11], raw[i + 13], 8 + raw[i + 9]
        out.append((i, sid, mid))
        i += 8 + flen + (13 if raw[i + 8] == 0xFD and raw[i + 10] & 1 else 0)
    return out


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return write_pair_tlog(tmp_path_factory.mktemp("s") / "clean.tlog", make_pair(2, 0.8, duration_s=120))


def test_one_flipped_stamp_bit_per_vehicle_is_left_out(clean: Path, tmp_path: Path, run_cli) -> None:
    raw = bytearray(clean.read_bytes())
    recs = _record_offsets(bytes(raw))
    gpi = {sid: off for off, sid, mid in recs[len(recs) // 2 :][::-1] if mid == 33}
    for off in gpi.values():
        raw[off + 1] ^= 0x10  # about nine years
    moved = next(off for off, sid, mid in recs[len(recs) // 3 :] if mid == 33)
    us = struct.unpack(">Q", raw[moved : moved + 8])[0] + int(12.7 * 86400e6)  # 12.7 days later
    raw[moved : moved + 8] = struct.pack(">Q", us)
    p = tmp_path / "bad.tlog"
    p.write_bytes(bytes(raw))
    ref = read_tlog(clean, types={"GLOBAL_POSITION_INT"})
    d = read_tlog(p, types={"GLOBAL_POSITION_INT"})
    assert d.stats.stamp_outliers == 3 and any("break the log's time order" in w for w in d.warnings)
    assert d.t_first_unix_s == ref.t_first_unix_s and d.t_last_unix_s == ref.t_last_unix_s
    n_ref = sum(ref.get(s, "GLOBAL_POSITION_INT")["vx"].size for s in (1, 2))
    assert sum(d.get(s, "GLOBAL_POSITION_INT")["vx"].size for s in (1, 2)) == n_ref - 3
    s = summarize_log(p)
    assert s.duration_s == pytest.approx(summarize_log(clean).duration_s) and s.damage["stamp_outliers"] == 3
    r = run_cli("latency", p, "--leader-sysid", "1", "--follower-sysid", "2", "--json", "--bootstrap", "50")
    assert r.code == 0, r.err
    assert r.json()["latency_s"] == pytest.approx(0.8, abs=0.01)


def test_damaged_dataflash_timeus_is_left_out(tmp_path: Path) -> None:
    p = make_pair(4, 0.5, duration_s=30, rate_hz=10)
    path = write_bin(tmp_path / "v.bin", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S - 100)
    clean = read_bin(path)
    raw = bytearray(path.read_bytes())
    # The TimeUS of the first XKF1 record after the middle: its highest byte set (years of boot time).
    xkf1 = clean.formats["XKF1"].type_id
    i = len(raw) // 2
    while not (raw[i] == 0xA3 and raw[i + 1] == 0x95 and raw[i + 2] == xkf1):
        i += 1
    raw[i + 3 + 6] = 0x7F
    bad = tmp_path / "bad.bin"
    bad.write_bytes(bytes(raw))
    d = read_bin(bad)
    assert d.stats.stamp_outliers == 1 and d.counts["XKF1"] == clean.counts["XKF1"] - 1
    assert d.first_last_boot_s["XKF1"] == clean.first_last_boot_s["XKF1"]
    s = summarize_log(bad)
    assert s.duration_s == pytest.approx(summarize_log(path).duration_s)


def test_frames_that_cannot_be_verified_make_no_vehicle(clean: Path, tmp_path: Path) -> None:
    # Two chained MAVLink 1 frames of message ids the dialect does not know, from systems 48 and 149.
    raw = bytearray(clean.read_bytes())
    recs = _record_offsets(bytes(raw))
    stamp = raw[recs[100][0] : recs[100][0] + 8]
    junk = b""
    for sid, mid in ((48, 52), (149, 53)):
        assert mid not in message_defs()
        junk += bytes(stamp) + bytes([0xFE, 3, 0, sid, 1, mid, 1, 2, 3, 0x12, 0x34])
    at = recs[101][0]
    raw[at:at] = junk
    p = tmp_path / "phantom.tlog"
    p.write_bytes(bytes(raw))
    d = read_tlog(p, verify="all")
    assert d.sysids == [1, 2] and d.stats.unverified_frames == 2
    assert [v.sysid for v in summarize_log(p).vehicles] == [1, 2]


def test_latency_and_logs_report_the_same_chain_damage(clean: Path, tmp_path: Path, run_cli) -> None:
    raw = bytearray(clean.read_bytes())
    rng = np.random.default_rng(3)
    for i in rng.choice(len(raw), len(raw) // 200, replace=False):
        raw[i] ^= 1 << int(rng.integers(0, 8))
    p = tmp_path / "flipped.tlog"
    p.write_bytes(bytes(raw))
    logs = summarize_log(p).damage
    lat = read_tlog(p, types={"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT"})
    assert lat.stats.unchained_bytes == logs["unchained_bytes"] > 0
    r = run_cli("latency", p, "--leader-sysid", "1", "--follower-sysid", "2", "--bootstrap", "20")
    assert f"skipped {logs['unchained_bytes']} bytes outside the record chain" in r.err
    assert "checked frames (the decoded types)" in r.err
    r = run_cli("logs", p)
    assert f"skipped {logs['unchained_bytes']} bytes outside the record chain" in r.err
    assert "checked frames (all types)" in r.err
