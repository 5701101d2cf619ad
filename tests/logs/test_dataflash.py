"""The DataFlash reader against pymavlink's DFReader, GPS time, damage and fuzzing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfscan_cli.errors import LfscanError, LogFormatError
from lfscan_cli.logs.dataflash import gps_to_unix_s, read_bin
from lfscan_cli.logs.dataflash_writer import DataFlashWriter
from tests.logs.synth import T0_UNIX_S, make_pair, unix_to_gps, write_bin


def _bin(tmp_path: Path, gps: bool = True, n_s: float = 20.0) -> Path:
    pair = make_pair(3, 0.5, duration_s=n_s, rate_hz=10)
    return write_bin(
        tmp_path / "v.bin", pair.leader_t, pair.leader_vel, sysid=7, boot_unix_s=T0_UNIX_S - 100.0, gps=gps
    )


def _dfreader(path: Path, types: list[str]) -> dict[str, list]:
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path))
    out: dict[str, list] = {t: [] for t in types}
    while True:
        m = r.recv_match(type=types)
        if m is None:
            break
        out[m.get_type()].append(m.to_dict())
    return out


def test_roundtrip_and_match_dfreader(tmp_path: Path) -> None:
    path = _bin(tmp_path)
    d = read_bin(path, types={"XKF1"})
    ref = _dfreader(path, ["XKF1", "GPS"])
    x = d.get("XKF1")
    assert x["VN"].size == len(ref["XKF1"])
    for col in ("TimeUS", "C", "VN", "VE", "VD", "Roll"):
        np.testing.assert_allclose(x[col], [m[col] for m in ref["XKF1"]], rtol=1e-6, err_msg=col)
    g = d.get("GPS")
    np.testing.assert_allclose(g["Lat"], [m["Lat"] for m in ref["GPS"]], rtol=1e-12)
    assert g["Lat"][0] == pytest.approx(47.0)  # L: degrees * 1e7 on disk, degrees back
    assert d.sysid == 7 and d.vehicle.startswith("ArduCopter")
    assert d.stats.damaged_bytes == 0 and d.stats.damaged_records == 0


def test_unix_time_from_gps_week_and_leap_seconds(tmp_path: Path) -> None:
    d = read_bin(_bin(tmp_path), types={"XKF1"})
    assert d.time_source == "gps" and not d.warnings
    # the writer put boot 0 at T0 - 100 s
    assert d.unix_offset_s == pytest.approx(T0_UNIX_S - 100.0, abs=1e-3)
    x = d.get("XKF1")
    np.testing.assert_allclose(x["time_unix_s"], x["time_boot_s"] + T0_UNIX_S - 100.0, atol=1e-3)
    # GPS-UTC was 17 s before 2017 and 18 s after
    wk, ms = unix_to_gps(np.array([1_500_000_000.0]), leap_s=18)
    assert gps_to_unix_s(wk, ms)[0] == pytest.approx(1_500_000_000.0)
    wk, ms = unix_to_gps(np.array([1_450_000_000.0]), leap_s=17)
    assert gps_to_unix_s(wk, ms)[0] == pytest.approx(1_450_000_000.0)


def test_falls_back_to_boot_time_with_a_warning(tmp_path: Path) -> None:
    d = read_bin(_bin(tmp_path, gps=False), types={"XKF1"})
    assert d.time_source == "boot" and d.unix_offset_s is None
    assert any("no GPS time" in w for w in d.warnings)
    x = d.get("XKF1")
    np.testing.assert_array_equal(x["time_unix_s"], x["time_boot_s"])


def test_skips_damaged_records(tmp_path: Path) -> None:
    path = _bin(tmp_path)
    raw = bytearray(path.read_bytes())
    clean = read_bin(path, types={"XKF1"})
    mid = len(raw) // 2
    raw[mid : mid + 40] = bytes(np.random.default_rng(5).integers(0, 256, 40, dtype=np.uint8))
    raw = raw[:-7]
    p2 = tmp_path / "damaged.bin"
    p2.write_bytes(bytes(raw))
    d = read_bin(p2, types={"XKF1"})
    assert d.stats.damaged_records >= 1 and d.stats.damaged_bytes > 0
    assert d.stats.truncated_tail_bytes > 0
    lost = clean.stats.records - d.stats.records
    assert 1 <= lost <= 4
    assert any("damaged" in w for w in d.warnings)


def test_not_a_bin_raises(tmp_path: Path) -> None:
    p = tmp_path / "x.bin"
    p.write_text("just text\n" * 100)
    with pytest.raises(LogFormatError):
        read_bin(p)
    p.write_bytes(b"")
    with pytest.raises(LogFormatError):
        read_bin(p)


def test_all_format_chars_roundtrip(tmp_path: Path) -> None:
    p = tmp_path / "all.bin"
    with DataFlashWriter(p) as w:
        w.add_format("TST", "QbBhHiIfdnNZ", "TimeUS,b,B,h,H,i,I,f,d,n,N,Z")
        w.add_format("TS2", "QcCeELMq", "TimeUS,c,C,e,E,L,M,q")
        w.write(
            "TST", TimeUS=5, b=-3, B=250, h=-30000, H=60000, i=-(2**30), I=2**31, f=1.5, d=2.25,
            n="abcd", N="sixteen chars!!", Z="a long text",
        )  # fmt: skip
        w.write(
            "TS2", TimeUS=5, c=-12.34, C=655.35, e=-123456.78, E=123456.78, L=-35.3629904, M=4, q=-(2**40)
        )
    d = read_bin(p)
    t, t2 = d.get("TST"), d.get("TS2")
    assert t["b"][0] == -3 and t["B"][0] == 250 and t["H"][0] == 60000 and t["I"][0] == 2**31
    assert t["f"][0] == 1.5 and t["d"][0] == 2.25 and t2["q"][0] == -(2**40) and t2["M"][0] == 4
    assert t["n"][0] == b"abcd" and t["Z"][0].rstrip(b"\0") == b"a long text"
    assert t2["c"][0] == pytest.approx(-12.34) and t2["C"][0] == pytest.approx(655.35)
    assert t2["e"][0] == pytest.approx(-123456.78) and t2["L"][0] == pytest.approx(-35.3629904)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    edits=st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete", "truncate"]),
            st.integers(0, 10**9),
            st.binary(max_size=30),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_fuzz_mutated_bins_raise_only_lfscan_errors(tmp_path_factory, edits) -> None:
    _read_mutated(tmp_path_factory.mktemp("b"), edits)


def _read_mutated(base: Path, edits):
    """Apply byte edits to a small log and read it: the BinData, or the LfscanError it raised.

    Anything but an LfscanError propagates and fails the calling test."""
    raw = bytearray(_bin(base, n_s=4.0).read_bytes())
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
    p = base / "m.bin"
    p.write_bytes(bytes(raw))
    try:
        return read_bin(p, types={"XKF1", "GPS"})
    except LfscanError as e:
        return e


def test_real_bins_match_dfreader(real_logs: Path) -> None:
    for name, n_xkf1, sysid in (
        ("macs_uavcybersim_s1_00000020.BIN", 1058, 1),
        ("macs_uavcybersim_s2_00000019.BIN", None, 2),
        ("flightcoach_real_pilot_0004.BIN", 2355, 1),
    ):
        path = real_logs / name
        d = read_bin(path, types={"XKF1"})
        assert d.sysid == sysid and d.time_source == "gps"
        x = d.get("XKF1")
        if n_xkf1 is not None:
            assert x["VN"].size == n_xkf1
        ref = _dfreader(path, ["XKF1"])["XKF1"]
        np.testing.assert_allclose(x["VN"], [m["VN"] for m in ref], rtol=1e-6)
        np.testing.assert_array_equal(x["C"], [m["C"] for m in ref])
        assert d.stats.damaged_records == 0


def test_real_bin_golden_counts(real_logs: Path) -> None:
    d = read_bin(real_logs / "macs_uavcybersim_s1_00000020.BIN", types=set())
    assert len(d.counts) == 60
    assert d.counts["XKF1"] == 1058 and d.counts["GPS"] == 264
    assert d.vehicle == "ArduCopter V4.5.7 (2a3dc4b7)"
    assert d.unix_offset_s == pytest.approx(1741119508.94, abs=0.05)


def test_damaged_parm_format_is_read_without_its_columns(tmp_path: Path) -> None:
    # Found by the fuzz test: shifting the bytes of the first FMT records gives a PARM format whose
    # columns are not Name/Value; the reader must go on (no KeyError), without those parameters.
    d = _read_mutated(
        tmp_path,
        [("insert", 0, b"\x00"), ("delete", 86, b"\x00" * 6), ("insert", 97063, b"\x00")],
    )
    assert not isinstance(d, LfscanError), d
    assert d.get("XKF1") is not None and d.get("XKF1")["VN"].size > 10
    assert d.stats.damaged_bytes > 0
    assert d.params == {}  # the clean log has SYSID_THISMAV; this PARM format has no Name/Value


def test_mode_char_m_is_one_unsigned_byte_like_ardupilot(tmp_path) -> None:
    """ArduPilot logs a flight mode (format char M) as uint8; pymavlink reads the same single byte."""
    from pymavlink import DFReader

    path = tmp_path / "m.bin"
    with DataFlashWriter(path) as w:
        w.write_row("MODE", 1_000_000, 17, 17, 2)
    log = DFReader.DFReader_binary(str(path), zero_time_base=True)
    m = log.recv_match(type="MODE")
    assert (m.Mode, m.ModeNum, m.Rsn) == (17, 17, 2)
    assert log.formats[log.name_to_id["MODE"]].len == 3 + 8 + 3
