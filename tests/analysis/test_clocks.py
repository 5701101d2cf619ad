"""Clocks that only look comparable: SITL DataFlash logs are flagged, and aligned by a tlog or an offset."""

from __future__ import annotations

from pathlib import Path

import pytest

from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs
from tests.logs.synth import T0_UNIX_S, make_pair, write_bin, write_pair_tlog

FAST = LatencyConfig(bootstrap_n=100)
LAG_S = 1.2
APART_S = 0.94  # the follower's SITL started this much later, but maps its boot to the leader's GPS base


@pytest.fixture(scope="module")
def sitl_flight(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("sitl")
    p = make_pair(21, LAG_S, duration_s=90, rate_hz=10.0)
    boot_l, boot_f = T0_UNIX_S - 12.0, T0_UNIX_S - 12.0 + APART_S
    sim = {"SIM_SPEEDUP": 1.0, "SIM_WIND_SPD": 0.0}
    out = {
        "leader": write_bin(d / "i0.BIN", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=boot_l, params=sim),
        "follower": write_bin(
            d / "i1.BIN",
            p.follower_t,
            p.follower_vel,
            sysid=2,
            boot_unix_s=boot_f,
            params=sim,
            gps_error_s=-APART_S,
        ),  # fmt: skip
        # The same flight's tlog: the logger's one UNIX clock, each vehicle's own boot time.
        "tlog": write_pair_tlog(d / "flight.tlog", p, boot_offsets_s=(12.0, 12.0 - APART_S)),
        "real_l": write_bin(d / "r0.BIN", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=boot_l),
        "real_f": write_bin(d / "r1.BIN", p.follower_t, p.follower_vel, sysid=2, boot_unix_s=boot_f),
    }
    return out


def test_sitl_logs_are_not_ok_without_alignment(sitl_flight) -> None:
    r = latency_from_logs([sitl_flight["leader"], sitl_flight["follower"]], config=FAST)
    assert r.clocks and "SITL" in r.clocks and r.verdict.startswith("clocks not comparable")
    assert not r.following
    assert r.latency_s == pytest.approx(LAG_S - APART_S, abs=0.02)  # the wrong answer it used to call ok


def test_a_tlog_of_the_same_flight_aligns_the_clocks(sitl_flight) -> None:
    r = latency_from_logs(
        [sitl_flight["leader"], sitl_flight["follower"]], config=FAST, clock_tlog=sitl_flight["tlog"]
    )
    assert r.clocks is None and r.verdict == "ok" and r.following
    assert r.latency_s == pytest.approx(LAG_S, abs=0.02)
    assert any("clocks aligned by flight.tlog" in w for w in r.warnings)


def test_an_offset_aligns_the_clocks(sitl_flight) -> None:
    r = latency_from_logs([sitl_flight["leader"], sitl_flight["follower"]], config=FAST, offset_s=APART_S)
    assert r.clocks is None and r.latency_s == pytest.approx(LAG_S, abs=0.02)


def test_real_vehicle_logs_are_compared_as_they_are(sitl_flight) -> None:
    r = latency_from_logs([sitl_flight["real_l"], sitl_flight["real_f"]], config=FAST)
    assert r.clocks is None and r.verdict == "ok" and r.latency_s == pytest.approx(LAG_S, abs=0.02)


def test_the_cli_says_so_in_one_verdict(run_cli, sitl_flight) -> None:
    r = run_cli("latency", sitl_flight["leader"], sitl_flight["follower"], "--json", "--bootstrap", "50")
    assert r.code == 0 and r.json()["verdict"].startswith("clocks not comparable")
    r = run_cli(
        "latency", sitl_flight["leader"], sitl_flight["follower"], "--clock-tlog", sitl_flight["tlog"],
        "--json", "--bootstrap", "50",
    )  # fmt: skip
    assert r.code == 0 and r.json()["verdict"] == "ok"


def test_real_sitl_logs_are_recognised(real_logs: Path) -> None:
    from lfscan_cli.logs.dataflash import read_bin

    assert read_bin(real_logs / "macs_uavcybersim_s1_00000020.BIN", types=set()).sitl
    assert not read_bin(real_logs / "flightcoach_real_pilot_0004.BIN", types=set()).sitl
