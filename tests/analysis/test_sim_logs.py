"""The embedded simulator's DataFlash logs: a follower whose commands arrive late shows that lag."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs

mav = mavutil.mavlink

DELAY_S = 0.6


def _both(clients, command: int, *params: float) -> None:
    """Send one COMMAND_LONG to both vehicles at the same instant, then collect both acks."""
    p = list(params) + [0.0] * (7 - len(params))
    for c in clients:
        c.drain()
        c.conn.mav.command_long_send(c.target, 1, command, 0, *p)
    for c in clients:
        ack = c.recv("COMMAND_ACK", 5.0, lambda m: m.command == command)
        assert ack.result == mav.MAV_RESULT_ACCEPTED


@pytest.mark.slow
def test_sim_follower_with_late_commands_shows_the_delay(tmp_path: Path) -> None:
    from lfscan_cli.sim.config import FaultConfig
    from lfscan_cli.sim.simulator import Simulator
    from tests.sim.conftest import Client, fast_config

    # Vehicle 2's link delays everything sent to it by DELAY_S: it flies vehicle 1's moves that late.
    cfg = fast_config(
        vehicles=2,
        logs_dir=str(tmp_path / "logs"),
        faults=(FaultConfig(), FaultConfig(extra_latency_s=DELAY_S)),
        speed_m_s=6.0,
        accel_m_s2=4.0,
    )
    with Simulator(cfg) as sim:
        c1 = Client(cfg.udp_port_base, target=1)
        c2 = Client(cfg.udp_port_base + 1, target=2)
        _fly(sim, c1, c2)
        b1, _ = sim.log_paths(1)
        b2, _ = sim.log_paths(2)
        for c in (c1, c2):
            c.close()
    r = latency_from_logs([b1, b2], config=LatencyConfig(bootstrap_n=100))
    assert (r.leader_sysid, r.follower_sysid) == (1, 2)
    assert r.following, r.verdict
    assert r.latency_s == pytest.approx(DELAY_S, abs=0.03), r.to_dict()["latency_s"]


def _pace(c1, c2, seconds: float) -> None:
    """Let `seconds` of real time pass while reading both links (unread sockets drop packets)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        c1.conn.recv_match(blocking=True, timeout=0.05)
        for c in (c1, c2):
            c.drain()


def _fly(sim, c1, c2) -> None:
    """Take both off together, then send both the same five position targets 2.2 s apart."""
    for c in (c1, c2):
        c.wait_link()
    _both((c1, c2), mav.MAV_CMD_DO_SET_MODE, 1, 4)
    for k in (1, 2):
        sim.wait_vehicle(k, lambda v: v.gps_ok, 5)
    _both((c1, c2), mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _both((c1, c2), mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
    for k in (1, 2):
        sim.wait_vehicle(k, lambda v: v.height_m > 4.5, 10)
    for north, east, down in ((8, 0, -5), (8, 6, -7), (0, 6, -5), (3, -4, -6), (0, 0, -5)):
        for c in (c1, c2):
            c.conn.mav.set_position_target_local_ned_send(
                0,
                c.target,
                1,
                mav.MAV_FRAME_LOCAL_NED,
                0b110111111000,
                north,
                east,
                down,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        _pace(c1, c2, 2.2)
    _pace(c1, c2, DELAY_S + 0.2)  # vehicle 2 receives the last move DELAY_S later
    for k in (1, 2):  # both settle at the last target
        sim.wait_vehicle(k, lambda v: abs(v.vn_m_s) + abs(v.ve_m_s) + abs(v.vd_m_s) < 0.1, 10)
    sim.flush_logs()
