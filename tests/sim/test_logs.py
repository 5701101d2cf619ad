"""DataFlash .BIN and ground-truth logs: readable by pymavlink's DFReader, consistent with the truth."""

from __future__ import annotations

import json

import pytest
from pymavlink import DFReader
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.sim import Simulator, gps_week_ms
from tests.sim.conftest import fast_config

pytestmark = pytest.mark.slow


def _read_bin(path) -> dict[str, list]:
    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    out: dict[str, list] = {}
    while True:
        m = log.recv_msg()
        if m is None:
            break
        out.setdefault(m.get_type(), []).append(m)
    return out


def test_bin_and_truth_logs_match(tmp_path, client_factory) -> None:
    cfg = fast_config(logs_dir=str(tmp_path / "logs"), response_delay_s=0.4, wind_gust_m_s=0.3, seed=5)
    with Simulator(cfg) as sim:
        c = client_factory(cfg.udp_port_base)
        c.wait_link()
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
        sim.wait_vehicle(1, lambda v: v.gps_ok, 5)
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 6) == mav.MAV_RESULT_ACCEPTED
        sim.wait_vehicle(1, lambda v: v.height_m > 5.5, 10)
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000, 15, -5, -6, 0, 0, 0, 0, 0, 0, 0, 0
        )
        sim.wait_vehicle(1, lambda v: abs(v.north_m - 15) < 1 and abs(v.east_m + 5) < 1, 10)
        # Flushed while running: a killed simulator leaves a readable log.
        sim.flush_logs()
        bin_path, truth_path = sim.log_paths(1)
        live = _read_bin(bin_path)
        assert len(live["XKF1"]) > 10
    assert bin_path.name.endswith("-sys1.BIN") and bin_path.parent == tmp_path / "logs"
    recs = _read_bin(bin_path)
    for name in ("FMT", "PARM", "MODE", "GPS", "XKF1", "POS", "BAT", "MAVC", "GUIP"):
        assert recs.get(name), f"no {name} records"
    parms = {p.Name: p.Value for p in recs["PARM"]}
    assert parms["WPNAV_SPEED"] == pytest.approx(1200.0) and parms["SYSID_THISMAV"] == 1
    assert [m.Mode for m in recs["MODE"]][:2] == [0, 4]
    cmds = [m.Cmd for m in recs["MAVC"]]
    assert mav.MAV_CMD_COMPONENT_ARM_DISARM in cmds and mav.MAV_CMD_NAV_TAKEOFF in cmds
    assert {0, 1} <= {m.C for m in recs["XKF1"]}

    rows = [json.loads(line) for line in truth_path.read_text().splitlines()]
    states = {r["time_us"]: r for r in rows if r["type"] == "state"}
    core0 = [m for m in recs["XKF1"] if m.C == 0]
    core1 = [m for m in recs["XKF1"] if m.C == 1]
    matched = 0
    moving = 0
    for m in core0:
        r = states.get(m.TimeUS)
        if r is None:
            continue
        matched += 1
        assert (m.VN, m.VE, m.VD) == pytest.approx((r["vn_m_s"], r["ve_m_s"], r["vd_m_s"]), abs=1e-3)
        moving += abs(r["vn_m_s"]) > 1.0
    assert matched == len(core0) and moving > 3
    # Core 1 is a second, noisier EKF core: not identical to the truth.
    assert any(abs(a.VN - b.VN) > 1e-3 for a, b in zip(core0, core1, strict=False))

    # GPS week/ms give real UNIX time (18 leap seconds), and DFReader's clock follows it.
    g = recs["GPS"][-1]
    r = states[g.TimeUS]
    week, ms = gps_week_ms(r["time_unix_s"])
    assert g.GWk == week and abs(g.GMS - ms) <= 1
    assert g._timestamp == pytest.approx(r["time_unix_s"], abs=0.01)

    # Each motion command: when it came, when it acted, and the applied delay.
    cmd_rows = [r for r in rows if r["type"] == "command"]
    assert [r["what"] for r in cmd_rows] == ["takeoff", "local_ned"]
    for r in cmd_rows:
        assert r["applied_delay_s"] == pytest.approx(0.4, abs=0.05)
    assert cmd_rows[1]["target_north_m"] == pytest.approx(15.0)
    assert cmd_rows[1]["target_east_m"] == pytest.approx(-5.0)
    # Until the delay has passed the vehicle still holds the takeoff target; after it, the new one.
    recv, applied = cmd_rows[1]["received_unix_s"], cmd_rows[1]["applied_unix_s"]
    before = [r for r in states.values() if recv < r["time_unix_s"] < applied - 0.02]
    after = [r for r in states.values() if r["time_unix_s"] > applied + 0.02]
    assert before and all(r["target_north_m"] == pytest.approx(0.0, abs=1e-3) for r in before)
    assert after and all(r["target_north_m"] == pytest.approx(15.0, abs=1e-3) for r in after)
    # The .BIN has the target when it was received (GUIP), the truth when it was applied.
    guip = recs["GUIP"][-1]
    assert (guip.pX, guip.pY, guip.pZ) == pytest.approx((15.0, -5.0, -6.0))
    assert guip._timestamp == pytest.approx(recv, abs=0.01)


def test_log_numbers_increase_like_ardupilot(tmp_path) -> None:
    for expected in (1, 2):
        with Simulator(fast_config(logs_dir=str(tmp_path))) as sim:
            bin_path, _ = sim.log_paths(1)
        assert bin_path.name == f"{expected:08d}-sys1.BIN"
    assert (tmp_path / "LASTLOG.TXT").read_text().strip() == "2"


def test_bin_starts_with_firmware_banner_and_names_the_vehicle(tmp_path) -> None:
    from lfscan_cli.logs.summary import summarize_log

    with Simulator(fast_config(logs_dir=str(tmp_path))) as sim:
        bin_path, _ = sim.log_paths(1)
    recs = _read_bin(bin_path)
    texts = [m.Message for m in recs["MSG"]]
    assert texts[0] == "ArduCopter V4.5.7 (lfscan-sim)"
    assert "Frame: QUAD/X" in texts
    # MODE's Mode column (format char M, ArduPilot's uint8 flight mode) reads back as the mode number.
    assert [m.Mode for m in recs["MODE"]][0] == recs["MODE"][0].ModeNum
    v = summarize_log(bin_path).vehicles[0]
    assert (v.type, v.firmware) == ("copter", "ArduCopter V4.5.7 (lfscan-sim)")
