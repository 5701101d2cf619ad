"""The tlog reader against pymavlink, on generated and real logs, and on damaged input."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfscan_cli.errors import LfscanError, LogFormatError
from lfscan_cli.logs.tlog import read_tlog
from lfscan_cli.logs.tlog_writer import TlogWriter

T0 = 1_760_000_000.0


def _mixed_tlog(path: Path, n: int = 200, seed: int = 0) -> Path:
    """Two vehicles (one MAVLink 1, one MAVLink 2), a GCS, several types, zero-truncated payloads."""
    rng = np.random.default_rng(seed)
    f = open(path, "wb")  # noqa: SIM115 - both writers share it
    w2 = TlogWriter(f)
    w1 = TlogWriter(f, mavlink1=True)
    for i in range(n):
        t = T0 + i * 0.05
        # vz and hdg are often 0: MAVLink 2 truncates those trailing zero bytes.
        vz = int(rng.integers(-50, 50)) if i % 3 else 0
        m = w2.mav(1).global_position_int_encode(
            i * 50, 470000000 + i, 150000000 - i, 500000, 20000, i, -i, vz, 0
        )
        w2.send(t, m, 1)
        m = w1.mav(2).global_position_int_encode(
            i * 50 + 7, 470000100, 150000100, 501000, 21000, -i, 2 * i, 3, 17
        )
        w1.send(t + 0.01, m, 2)
        if i % 10 == 0:
            w2.send(t + 0.02, w2.mav(1).heartbeat_encode(2, 3, 81, 4, 4), 1)
            w1.send(t + 0.021, w1.mav(2).heartbeat_encode(2, 3, 81, 4, 4), 2)
            w2.send(t + 0.03, w2.mav(255, 190).heartbeat_encode(6, 8, 0, 0, 4), 255, 190)
            w2.send(t + 0.04, w2.mav(1).statustext_encode(6, f"hello {i}".encode()), 1)
        w2.send(t + 0.025, w2.mav(1).attitude_encode(i * 50, 0.1 * i, -0.2, 0.3, 0.0, 0.0, 0.0), 1)
    f.close()
    return path


def _pymavlink_messages(path: Path) -> list:
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        if msg.get_type() == "BAD_DATA":
            continue
        out.append((msg._timestamp, msg.get_srcSystem(), msg.get_type(), msg.to_dict()))
    return out


def test_matches_pymavlink_on_a_mixed_v1_v2_log(tmp_path: Path) -> None:
    path = _mixed_tlog(tmp_path / "mixed.tlog")
    ref = _pymavlink_messages(path)
    d = read_tlog(path)
    counts: dict = {}
    for _, sid, name, _ in ref:
        counts[(sid, name)] = counts.get((sid, name), 0) + 1
    assert d.counts == counts
    assert d.stats.mavlink1_frames > 0 and d.stats.mavlink2_frames > 0
    assert d.stats.crc_errors == 0 and d.stats.damaged_bytes == 0
    for sid in (1, 2):
        gpi = d.get(sid, "GLOBAL_POSITION_INT")
        rows = [r for r in ref if r[1] == sid and r[2] == "GLOBAL_POSITION_INT"]
        for field in ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg"):
            np.testing.assert_array_equal(gpi[field], [r[3][field] for r in rows], err_msg=field)
        np.testing.assert_allclose(gpi["time_unix_s"], [r[0] for r in rows], atol=1e-6)
    texts = d.get(1, "STATUSTEXT")["text"]
    assert texts[0].rstrip(b"\0") == b"hello 0"


def test_decodes_only_wanted_types_and_sysids(tmp_path: Path) -> None:
    path = _mixed_tlog(tmp_path / "mixed.tlog", n=50)
    d = read_tlog(path, types={"ATTITUDE"}, sysids={1})
    assert set(d.series) == {(1, "ATTITUDE")}
    assert d.counts[(2, "GLOBAL_POSITION_INT")] == 50  # counted, not decoded
    np.testing.assert_allclose(d.get(1, "ATTITUDE")["roll"], 0.1 * np.arange(50), rtol=1e-6)


def test_skips_garbage_and_counts_crc_errors(tmp_path: Path) -> None:
    path = _mixed_tlog(tmp_path / "mixed.tlog", n=100)
    raw = bytearray(path.read_bytes())
    clean = read_tlog(path)
    # 1) text and random bytes in the middle, 2) one flipped payload byte, 3) a cut-off last record.
    cut = len(raw) // 2
    # align the insertion on a record boundary: find a stamp + magic after cut
    while not (raw[cut + 8] in (0xFE, 0xFD) and 1.7e15 < struct.unpack(">Q", raw[cut : cut + 8])[0] < 1.8e15):
        cut += 1
    junk = b"NMEA $GPGGA,123519,4807.038,N*47\r\n" + bytes(
        np.random.default_rng(1).integers(0, 256, 300, dtype=np.uint8)
    )
    damaged = raw[:cut] + junk + raw[cut:]
    flip = 200  # inside an early frame's payload
    while damaged[flip - 8] not in (0xFE, 0xFD):
        flip += 1
    damaged[flip + 4] ^= 0x55
    damaged = damaged[:-5]
    p2 = tmp_path / "damaged.tlog"
    p2.write_bytes(bytes(damaged))
    d = read_tlog(p2)
    assert d.stats.damaged_bytes >= len(junk)
    assert d.stats.crc_errors >= 1
    assert d.stats.truncated_tail_bytes > 0
    lost = sum(clean.counts.values()) - sum(d.counts.values())
    assert 1 <= lost <= 3  # the flipped frame, the cut last frame, maybe one next to the junk
    assert d.warnings


def test_not_a_tlog_raises_log_format_error(tmp_path: Path) -> None:
    p = tmp_path / "x.tlog"
    p.write_text("hello, this is not a tlog\n" * 50)
    with pytest.raises(LogFormatError):
        read_tlog(p)
    p.write_bytes(b"")
    with pytest.raises(LogFormatError):
        read_tlog(p)
    p.write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8)))
    with pytest.raises(LogFormatError):
        read_tlog(p)


_CLEAN: dict[str, bytes] = {}


def _clean_bytes(tmp_path_factory) -> bytes:
    if "b" not in _CLEAN:
        p = tmp_path_factory.mktemp("fuzz") / "f.tlog"
        _CLEAN["b"] = _mixed_tlog(p, n=30).read_bytes()
    return _CLEAN["b"]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    edits=st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete", "truncate"]),
            st.integers(0, 10**9),
            st.binary(max_size=40),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_fuzz_mutated_tlogs_raise_only_lfscan_errors(tmp_path_factory, edits) -> None:
    raw = bytearray(_clean_bytes(tmp_path_factory))
    for op, pos, data in edits:
        if not raw:
            break
        i = pos % len(raw)
        if op == "flip":
            raw[i] ^= 0xFF
        elif op == "insert":
            raw[i:i] = data
        elif op == "delete":
            del raw[i : i + 1 + len(data)]
        else:
            del raw[i:]
    p = tmp_path_factory.mktemp("m") / "m.tlog"
    p.write_bytes(bytes(raw))
    try:
        d = read_tlog(p, types={"GLOBAL_POSITION_INT", "HEARTBEAT"})
    except LfscanError:
        return
    # Whatever was decoded passed the CRC: the values are ones the writer produced.
    g = d.get(1, "GLOBAL_POSITION_INT")
    if g is not None:
        assert set(g["time_boot_ms"].tolist()) <= {i * 50 for i in range(30)}
        assert np.all(g["vx"] == g["time_boot_ms"] // 50)


def test_real_tlog_golden_counts_and_values(real_logs: Path) -> None:
    path = real_logs / "uavlogviewer_vtol.tlog"
    d = read_tlog(path, types={"GLOBAL_POSITION_INT"})
    golden = {
        "GLOBAL_POSITION_INT": 807,
        "LOCAL_POSITION_NED": 807,
        "GPS_RAW_INT": 799,
        "ATTITUDE": 888,
        "HEARTBEAT": 199,
        "PARAM_VALUE": 1147,
        "STATUSTEXT": 10,
        "MISSION_ITEM": 260,
        "SYS_STATUS": 796,
        "VFR_HUD": 878,
    }
    for name, n in golden.items():
        assert d.counts[(1, name)] == n, name
    assert len(d.counts) == 41 and d.sysids == [1]
    assert d.stats.crc_errors == 0 and d.stats.damaged_bytes == 0
    assert d.t_last_unix_s - d.t_first_unix_s == pytest.approx(207.6, abs=0.1)
    g = d.get(1, "GLOBAL_POSITION_INT")
    assert g["vx"][:3].tolist() == [-188, -187, -185]
    assert g["lat"][0] == -353629904


def test_time_jumps_are_counted(tmp_path: Path) -> None:
    p = tmp_path / "jumps.tlog"
    with TlogWriter(p) as w:
        for t in [0.0, 0.1, 0.2, 30.0, 30.1, 29.0, 29.1]:
            w.send(T0 + t, w.mav(1).heartbeat_encode(2, 3, 81, 4, 4), 1)
    d = read_tlog(p)
    assert d.stats.time_jumps == 2  # +29.8 s forward, -1.1 s backward
    assert d.counts[(1, "HEARTBEAT")] == 7


def test_signed_mavlink2_frames(tmp_path: Path) -> None:
    p = tmp_path / "signed.tlog"
    with TlogWriter(p) as w:
        mav = w.mav(3)
        mav.signing.secret_key = bytes(range(32))
        mav.signing.link_id = 1
        mav.signing.sign_outgoing = True
        for i in range(20):
            w.send(T0 + i * 0.1, mav.global_position_int_encode(i, 1, 2, 3, 4, i, 0, 0, 0), 3)
    d = read_tlog(p, types={"GLOBAL_POSITION_INT"})
    assert d.stats.signed_frames == 20 and d.stats.crc_errors == 0 and d.stats.damaged_bytes == 0
    assert d.get(3, "GLOBAL_POSITION_INT")["vx"].tolist() == list(range(20))


def test_verify_wanted_checks_only_decoded_types(tmp_path: Path) -> None:
    p = tmp_path / "v.tlog"
    f = open(p, "wb")  # noqa: SIM115
    w = TlogWriter(f)
    second_att = 0
    for i in range(10):
        if i == 1:
            second_att = f.tell()
        w.send(T0 + i, w.mav(1).attitude_encode(i, 0.1, 0.2, 0.3, 0, 0, 0), 1)
        w.send(T0 + i + 0.5, w.mav(1).global_position_int_encode(i, 1, 2, 3, 4, 5, 6, 7, 8), 1)
    f.close()
    raw = bytearray(p.read_bytes())
    raw[second_att + 8 + 14] ^= 0xFF  # a payload byte of the second ATTITUDE frame
    p.write_bytes(bytes(raw))
    all_ = read_tlog(p, types={"GLOBAL_POSITION_INT"}, verify="all")
    wanted = read_tlog(p, types={"GLOBAL_POSITION_INT"})
    assert all_.stats.crc_errors == 1 and all_.counts[(1, "ATTITUDE")] == 9
    assert wanted.stats.crc_errors == 0 and wanted.stats.crc_checked == 10
    assert wanted.get(1, "GLOBAL_POSITION_INT")["vx"].tolist() == [5] * 10


def test_records_slightly_out_of_order_are_no_time_jump(tmp_path: Path) -> None:
    # Two threads of a logger stamp and write in a race: a stamp 0.2 ms behind its predecessor.
    p = tmp_path / "race.tlog"
    with TlogWriter(p) as w:
        for t in [0.0, 0.1, 0.2002, 0.2, 0.3, 0.4]:
            w.send(T0 + t, w.mav(1).heartbeat_encode(2, 3, 81, 4, 4), 1)
    d = read_tlog(p)
    assert d.stats.time_jumps == 0 and not any("time jump" in x for x in d.warnings)


def test_live_recording_stamps_never_go_backwards_but_built_logs_keep_theirs(tmp_path: Path) -> None:
    p = tmp_path / "live.tlog"
    w = TlogWriter(p)
    hb = w.mav(1).heartbeat_encode(2, 3, 81, 4, 4).pack(w.mav(1))
    w.write(hb, T0 + 1.0)
    w.write(hb, T0 + 0.5)  # a thread that read its clock before the previous writer took the lock
    w.write_frame(T0 + 0.25, hb)  # a built log keeps the stamp it is given
    w.close()
    w.write(hb, T0 + 9.0)  # after close: ignored
    raw = p.read_bytes()
    n = len(hb) + 8
    stamps = [struct.unpack(">Q", raw[i : i + 8])[0] for i in range(0, len(raw), n)]
    assert stamps == [int(T0 * 1e6) + 1_000_000, int(T0 * 1e6) + 1_000_000, int(T0 * 1e6) + 250_000]
    assert w.records == 3
    # A path is appended to, never truncated.
    with TlogWriter(p) as w2:
        w2.write_frame(T0 + 2.0, hb)
    assert len(p.read_bytes()) == 4 * n
