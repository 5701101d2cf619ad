"""Every DataFlash generation pymavlink's DFReader reads, read alike: counts, values and UNIX time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.logs.dataflash import read_bin
from tests.logs.synth_old import LEAP_2014_S, START_UNIX_S, write_old_bin

GENERATIONS = ["ac31", "ac32", "gpsonly", "px4"]


def _dfreader(path: Path) -> tuple[str, dict[str, list]]:
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path))
    out: dict[str, list] = {}
    while (m := r.recv_match()) is not None:
        out.setdefault(m.get_type(), []).append(m)
    return type(r.clock).__name__, out


@pytest.mark.parametrize("gen", GENERATIONS)
def test_generation_reads_like_dfreader(tmp_path: Path, gen: str) -> None:
    path = write_old_bin(tmp_path / f"{gen}.bin", gen)
    d = read_bin(path)
    clock, ref = _dfreader(path)
    assert d.counts == {k: len(v) for k, v in ref.items()}
    assert d.stats.damaged_bytes == 0 and d.stats.damaged_records == 0 and d.stats.unknown_types == 0
    assert d.time_source == "gps"
    # DFReader subtracts 18 leap seconds whatever the date; in 2014 GPS - UTC was 16 s.
    dfr_leap_fix = 18 - LEAP_2014_S if gen != "px4" else 0.0
    g = d.get("GPS")
    dfr_gps = np.array([m._timestamp for m in ref["GPS"]]) + dfr_leap_fix
    if clock == "DFReaderClock_gps_interpolated":
        # DFReader interpolates by message rate, lfscan by file position: both within one GPS period.
        np.testing.assert_allclose(g["time_unix_s"], dfr_gps, atol=0.55)
    else:
        np.testing.assert_allclose(g["time_unix_s"], dfr_gps, atol=1e-3)
    assert g["time_unix_s"][0] == pytest.approx(START_UNIX_S, abs=0.6)
    for name, msgs in ref.items():
        if name in d.series and name not in ("FMT", "PARM", "MSG"):
            cols = [c for c in msgs[0].get_fieldnames() if c in d.series[name]]
            for c in cols:
                got = d.series[name][c]
                if got.dtype.kind in "fiu":
                    np.testing.assert_allclose(got, [getattr(m, c) for m in msgs], rtol=1e-6, err_msg=c)


def test_arducopter_31_fmt_of_fmt_with_four_names_is_no_damage(tmp_path: Path) -> None:
    d = read_bin(write_old_bin(tmp_path / "ac31.bin", "ac31"))
    assert d.counts["FMT"] == 6 and d.stats.damaged_bytes == 0
    assert d.formats["FMT"].columns == ("Type", "Length", "Name", "Format", "Columns")
    assert d.vehicle == "ArduCopter V3.1.5 (3c57e771)" and d.sysid == 3
    assert not any("no GPS time" in w for w in d.warnings)
    # GPS TimeMS is GPS time of week, not boot time: the boot clock of a GPS record is T.
    np.testing.assert_allclose(d.get("GPS")["time_boot_s"], d.get("GPS")["T"] * 1e-3)
    ekf = d.get("EKF1")
    np.testing.assert_allclose(ekf["time_unix_s"] - ekf["time_boot_s"], START_UNIX_S - 40.0, atol=1e-3)


def test_old_ekf1_velocities_feed_the_latency(tmp_path: Path) -> None:
    from lfscan_cli.analysis.series import from_bin

    v = from_bin(read_bin(write_old_bin(tmp_path / "ac32.bin", "ac32"), types={"EKF1"}))
    assert v.message == "EKF1" and v.clock == "gps" and v.t_s.size == 300
    assert v.t_s[0] == pytest.approx(START_UNIX_S, abs=1e-3)


def test_short_and_repeated_column_names_still_decode(tmp_path: Path) -> None:
    from tests.logs.synth_old import _Raw

    r = _Raw()
    r.add(129, "ODD", "Ihh", "TimeMS,A")  # one column unnamed
    r.add(130, "DUP", "Ihh", "TimeMS,A,A")  # a repeated name
    for k in range(5):
        r.rec("ODD", 1000 + k, k, -k)
        r.rec("DUP", 1000 + k, k, 2 * k)
    p = tmp_path / "odd.bin"
    p.write_bytes(bytes(r.out))
    d = read_bin(p)
    assert d.get("ODD")["_2"].tolist() == [0, -1, -2, -3, -4]
    assert d.get("DUP")["A_2"].tolist() == [0, 2, 4, 6, 8] and d.stats.damaged_bytes == 0


@pytest.mark.slow  # ~5 s: DFReader walks both logs in Python
@pytest.mark.parametrize("name", ["macs_uavcybersim_s1_00000020.BIN", "flightcoach_real_pilot_0004.BIN"])
def test_real_logs_count_every_type_like_dfreader(real_logs: Path, name: str) -> None:
    path = real_logs / name
    d = read_bin(path)
    clock, ref = _dfreader(path)
    assert clock == "DFReaderClock_usec"
    assert d.counts == {k: len(v) for k, v in ref.items()}
    assert d.stats.stamp_outliers == 0 and d.stats.damaged_bytes == 0
    np.testing.assert_allclose(d.get("GPS")["time_unix_s"], [m._timestamp for m in ref["GPS"]], atol=2e-3)


def _as_text_log(binary: Path, out: Path) -> Path:
    """The text form of a binary log, line by line from DFReader (what 'convert .bin to .log' writes)."""
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(binary))
    lines = []
    while (m := r.recv_match()) is not None:
        # FMT: every element (a 3.1 FMT-of-FMT names only 4 columns, but each FMT record holds 5)
        raw = list(m._elements) if m.get_type() == "FMT" else [getattr(m, c) for c in m.get_fieldnames()]
        vals = [v.split(b"\0")[0].decode("latin-1") if isinstance(v, bytes) else str(v) for v in raw]
        lines.append(", ".join([m.get_type(), *vals]))
    out.write_text("\n".join(lines) + "\n")
    return out


@pytest.mark.parametrize("gen", ["modern", "ac31"])
def test_text_logs_read_like_their_binary_and_dfreader_text(tmp_path: Path, gen: str) -> None:
    from pymavlink import DFReader

    from tests.logs.synth import T0_UNIX_S, make_pair, write_bin

    if gen == "modern":
        p = make_pair(9, 0.5, duration_s=20, rate_hz=10)
        binary = write_bin(tmp_path / "v.bin", p.leader_t, p.leader_vel, sysid=4, boot_unix_s=T0_UNIX_S - 30)
    else:
        binary = write_old_bin(tmp_path / "ac31.bin", "ac31")
    text = _as_text_log(binary, tmp_path / "v.log")
    b, t = read_bin(binary), read_bin(text)
    assert t.counts == b.counts and t.sysid == b.sysid and t.vehicle == b.vehicle
    assert t.unix_offset_s == pytest.approx(b.unix_offset_s, abs=1e-3)
    for name in ("XKF1", "EKF1", "GPS"):
        if name in b.series:
            np.testing.assert_allclose(
                t.series[name]["time_unix_s"], b.series[name]["time_unix_s"], atol=1e-3
            )
            for c in ("VN", "Lat", "C"):
                if c in b.series[name]:
                    np.testing.assert_allclose(t.series[name][c], b.series[name][c], rtol=1e-6, atol=1e-6)
    assert any("text log" in w for w in t.warnings) and not any("unreadable" in w for w in t.warnings)
    r = DFReader.DFReader_text(str(text))
    n = {}
    while (m := r.recv_match()) is not None:
        n[m.get_type()] = n.get(m.get_type(), 0) + 1
    assert {k: v for k, v in n.items()} == t.counts


def test_text_log_damage_is_skipped_lines(tmp_path: Path, run_cli) -> None:
    text = _as_text_log(write_old_bin(tmp_path / "ac32.bin", "ac32"), tmp_path / "v.log")
    lines = text.read_text().splitlines()
    lines[50] = "EKF1, not, numbers"
    lines[60] = "NOPE, 1, 2"
    text.write_text("\n".join(lines) + "\n")
    d = read_bin(text)
    assert any("2 unreadable lines skipped" in w for w in d.warnings)
    r = run_cli("logs", text, "--json")
    assert r.code == 0 and r.json()["logs"][0]["format"] == "bin"
