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
