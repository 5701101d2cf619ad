"""The recording relay, the run logs and the predictive motion model, without a simulator."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.errors import LinkError
from lfscan_cli.flight.follower import MotionLimits, MotionProfile
from lfscan_cli.flight.relay import FrameSplitter, Relay, parse_url
from lfscan_cli.flight.runlog import EventLog, TlogWriter, read_events


def _frames(n: int, sysid: int = 1) -> list[bytes]:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for i in range(n):
        msg = mav.MAVLink_global_position_int_message(i, 473977420 + i, 85455940, 500000, 1000, 10, -5, 0, 0)
        out.append(msg.pack(m))
    hb = mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3)
    out.append(hb.pack(m))
    return out


def test_splitter_handles_garbage_and_split_frames() -> None:
    frames = _frames(5)
    stream = b"junk" + frames[0] + b"\x00\x01" + b"".join(frames[1:])
    sp = FrameSplitter()
    got = []
    for i in range(0, len(stream), 7):  # arbitrary TCP-like chunking
        got += sp.feed(stream[i : i + 7])
    assert got == frames
    # A MAVLink 1 frame and a signed MAVLink 2 frame.
    v1 = mav.MAVLink(None, srcSystem=3, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    f1 = mav.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3).pack(v1, force_mavlink1=True)
    assert FrameSplitter().feed(f1) == [f1]
    signed = bytearray(frames[0])
    signed[2] |= 0x01
    signed += bytes(13)
    assert FrameSplitter().feed(bytes(signed) + frames[1]) == [bytes(signed), frames[1]]


@pytest.mark.parametrize(
    "url,kind,host,port",
    [
        ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
        ("udp://:14550", "udpin", "0.0.0.0", 14550),
        ("udpout://10.0.0.2:14550", "udpout", "10.0.0.2", 14550),
        ("tcpout://127.0.0.1:5760", "tcpout", "127.0.0.1", 5760),
        ("tcp://127.0.0.1:5770", "tcpout", "127.0.0.1", 5770),
        ("tcpin://0.0.0.0:5760", "tcpin", "0.0.0.0", 5760),
    ],
)
def test_parse_url(url, kind, host, port) -> None:
    ep = parse_url(url)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)


@pytest.mark.parametrize("url", ["serial:///dev/ttyUSB0:57600", "http://x:1", "udpin://0.0.0.0", "nonsense"])
def test_parse_url_rejects(url) -> None:
    with pytest.raises(LinkError):
        parse_url(url)


def test_relay_forwards_both_ways_and_records_a_readable_tlog(tmp_path) -> None:
    from pymavlink import mavutil

    tlog = TlogWriter(tmp_path / "flight.tlog")
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(2.0)
    relay = Relay(f"udpout://127.0.0.1:{veh.getsockname()[1]}", tlog, name="v")
    relay.start()
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", int(relay.mavsdk_url.rsplit(":", 1)[1])))
    gcs.settimeout(2.0)
    try:
        up = _frames(3, sysid=255)
        for f in up:
            gcs.sendto(f, ("127.0.0.1", relay._gcs.getsockname()[1]))
        got_up = [veh.recvfrom(2048)[0] for _ in up]
        assert got_up == up
        down = _frames(4, sysid=1)
        for f in down:
            veh.sendto(f, ("127.0.0.1", relay._veh.getsockname()[1]))
        got_down = [gcs.recvfrom(2048)[0] for _ in down]
        assert got_down == down
    finally:
        relay.stop()
        tlog.close()
        veh.close()
        gcs.close()
    assert relay.frames_to_vehicle == len(up) == 4 and relay.frames_from_vehicle == len(down) == 5
    conn = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    srcs = []
    while (m := conn.recv_match()) is not None:
        srcs.append((m.get_srcSystem(), m.get_type()))
        assert abs(m._timestamp - time.time()) < 60
    assert srcs.count((255, "GLOBAL_POSITION_INT")) == 3 and srcs.count((1, "GLOBAL_POSITION_INT")) == 4
    assert srcs.count((255, "HEARTBEAT")) == 1 and srcs.count((1, "HEARTBEAT")) == 1


def test_event_log_is_line_json_and_survives_a_torn_line(tmp_path) -> None:
    ev = EventLog(tmp_path / "events.jsonl")
    ev.log("follower_target", sysid=2, north_m=np.float64(1.5), vel=np.array([1.0, 2.0]), bad=float("nan"))
    ev.close()
    with open(tmp_path / "events.jsonl", "ab") as f:
        f.write(b'{"t_unix_s": 1, "kind": "tor')
    e = read_events(tmp_path / "events.jsonl")
    assert len(e) == 1 and e[0]["north_m"] == 1.5 and e[0]["vel"] == [1.0, 2.0] and e[0]["bad"] is None


def test_motion_profile_matches_the_autopilot_controller() -> None:
    from lfscan_cli.sim.physics import Copter, Limits

    lim = MotionLimits(speed_m_s=5.0, speed_up_m_s=2.5, speed_down_m_s=1.5, accel_m_s2=2.5, accel_z_m_s2=1.0)
    p0, p1 = np.zeros(3), np.array([4.0, 0.0, 0.0])
    prof = MotionProfile(p0, p1, 100.0, lim)
    # The simulator's copter flying the same step, gust-free: the model's reference is where it is.
    c = Copter(0.0, 0.0, 0.0, seed=0, gust_m_s=0.0, tau_s=1.0)
    sim_lim = Limits(5.0, 2.5, 1.5, 2.5, 1.0)
    dt = 0.02
    err = []
    for k in range(1, 200):
        c.step(dt, sim_lim, pos=(4.0, 0.0, 0.0), vel=None)
        ref, vref, _ = prof.at(100.0 + k * dt)
        err.append(abs(ref[0] - c.n))
    assert max(err) < 0.1
    ref, v, done = prof.at(100.0 + prof.duration_s + 1)
    assert done and np.allclose(ref, p1) and np.allclose(v, 0)
    s = [prof.at(100.0 + t)[0][0] for t in np.linspace(0, prof.duration_s, 50)]
    assert (
        np.all(np.diff(s) >= -1e-12)
        and max(prof.at(100.0 + t)[1][0] for t in np.linspace(0, 5, 100)) <= 5.0 + 1e-9
    )
    # A vertical move uses the climb limits.
    up = MotionProfile(p0, np.array([0.0, 0.0, -3.0]), 0.0, lim)
    assert max(-up.at(t)[1][2] for t in np.linspace(0, up.duration_s, 200)) <= 2.5 + 1e-9
