"""A link no stranger can take over, and every way out ends at home (embedded simulator).

- A flood of junk (random bytes, frames with a bad CRC, valid frames of another system) at 500
  datagrams/s on the follower's port: the follower still gets its >= 14 motion commands per second,
  the junk is counted in the summary and warned about; meanwhile a ground station on --gcs-out sees
  both vehicles and what it sends back reaches neither.
- A fake autopilot heartbeating on the leader's port: refused (both named) without --leader-sysid,
  ignored with it (the real vehicle gets the RTL).
- MAVLink 2 signing both ways: a signing vehicle ignores an unsigned lfscan, lfscan ignores a vehicle
  signing with another key, the same key works; `lfscan signing setup` puts a key on a vehicle.
- Disk full in mid-flight: a warning, both RTL and land at launch, exit 1, the logs up to then kept.
"""

from __future__ import annotations

import json
import os
import random
import socket
import threading
import time
from pathlib import Path

import pytest

from lfscan_cli.flight.fly import fly_sitl, truth_landed_at_launch
from lfscan_cli.flight.mission import FlightConfig
from lfscan_cli.flight.runlog import read_events
from lfscan_cli.sim.config import SimConfig
from lfscan_cli.sim.simulator import Simulator
from tests.flight.conftest import FAST_SIM, free_udp_pair

pytestmark = pytest.mark.slow


def _frame(sysid: int, msg, bad_crc: bool = False) -> bytes:
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=1)
    fr = bytearray(msg.pack(mav))
    if bad_crc:
        fr[-1] ^= 0xFF
    return bytes(fr)


class Junk(threading.Thread):
    """Sends junk datagrams to 127.0.0.1:port at `rate_hz` from its own socket until stopped."""

    def __init__(self, port: int, rate_hz: float = 500.0) -> None:
        super().__init__(daemon=True)
        from pymavlink.dialects.v20 import ardupilotmega as m

        self.port, self.period = port, 1.0 / rate_hz
        self.stop = threading.Event()
        self.sent = 0
        pos = m.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0)
        hb = m.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
        rng = random.Random(0)
        self.kinds = [
            lambda: bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 60))),
            lambda: _frame(2, pos, bad_crc=True),
            lambda: _frame(7, hb),  # a valid frame of a stranger's system
        ]

    def run(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        nxt = time.monotonic()
        while not self.stop.is_set():
            try:
                s.sendto(self.kinds[self.sent % 3](), ("127.0.0.1", self.port))
                self.sent += 1
            except OSError:
                pass
            nxt += self.period
            time.sleep(max(0.0, nxt - time.monotonic()))
        s.close()


def _fly(inputs, run: Path, *, steps: int = 3, sim: dict | None = None, step_hook=None, sim_hook=None, **kw):
    holder: dict = {}

    def hook(s):
        holder["sim"] = s
        if sim_hook is not None:
            sim_hook(s)

    res = fly_sitl(
        inputs,
        run,
        seed=1,
        sim_overrides={**FAST_SIM, "udp_port_base": free_udp_pair(), **(sim or {})},
        config=FlightConfig(max_steps=steps, step_timeout_s=20.0, land_timeout_s=90.0),
        sim_hook=hook,
        step_hook=(lambda k, m: step_hook(k, m, holder["sim"])) if step_hook else None,
        **kw,
    )
    return res, holder["sim"]


def test_junk_flood_and_a_read_only_ground_station(small_inputs, tmp_path) -> None:
    from pymavlink import mavutil

    inputs, _ = small_inputs
    gcs_port = free_udp_pair()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=250)
    heard: dict[int, int] = {}
    talk_back = threading.Event()

    def listen() -> None:
        sent_back = 0
        while not talk_back.is_set():
            m = listener.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            heard[m.get_srcSystem()] = heard.get(m.get_srcSystem(), 0) + 1
            if sent_back < 20 and m.get_type() == "HEARTBEAT":
                # A ground station that tries to take over: RTL to whoever sent that heartbeat.
                listener.mav.command_long_send(m.get_srcSystem(), 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
                sent_back += 1

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    junk: dict = {}
    counts: dict = {}

    def sim_hook(sim) -> None:
        port = int(sim.connection_urls()[1].rsplit(":", 1)[1])
        junk["t"] = Junk(port)
        junk["t"].start()

    def step_hook(k, mission, sim) -> None:
        counts.setdefault("first", (time.time(), sim.vehicle(2).commands))
        counts["last"] = (time.time(), sim.vehicle(2).commands)

    try:
        res, sim = _fly(inputs, tmp_path / "run", steps=4, sim_hook=sim_hook, step_hook=step_hook,
                        gcs_out=f"udp:127.0.0.1:{gcs_port}")  # fmt: skip
    finally:
        junk["t"].stop.set()
        talk_back.set()
        th.join(2)
        listener.close()
    assert res.exit_code == 0 and res.summary["end_reason"] == "max_steps", res.message
    for k in (1, 2):
        ok, dist = truth_landed_at_launch(sim, k)
        assert ok, (k, dist)
    (t0, c0), (t1, c1) = counts["first"], counts["last"]
    rate = (c1 - c0) / (t1 - t0)
    junk_rate = junk["t"].sent / max(1e-3, res.summary["duration_s"])
    fl = res.summary["links"]["follower"]
    print(f"junk {junk_rate:.0f}/s: follower got {rate:.1f} commands/s; refused {fl['refused']} "
          f"(junk {fl['junk_datagrams']}, bad CRC {fl['bad_crc_frames']}, foreign {fl['foreign_frames']})")  # fmt: skip
    assert junk_rate > 300 and rate >= 14.0
    assert fl["junk_datagrams"] > 100 and fl["bad_crc_frames"] > 100 and fl["foreign_frames"] > 100
    assert fl["other_autopilots"] == [7] and res.summary["links"]["leader"]["refused"] == 0
    assert "link_junk" in [e["kind"] for e in read_events(tmp_path / "run" / "events.jsonl")]
    # The ground station saw both vehicles, and its RTL commands reached neither (all steps flown).
    assert heard.get(1, 0) > 20 and heard.get(2, 0) > 20, heard
    assert res.summary["steps"] == 4


def _hb_sender(port: int, sysid: int, stop: threading.Event) -> threading.Thread:
    from pymavlink.dialects.v20 import ardupilotmega as m

    def run() -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        hb = m.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
        while not stop.is_set():
            s.sendto(_frame(sysid, hb), ("127.0.0.1", port))
            stop.wait(0.5)
        s.close()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_fake_autopilot_on_the_leader_port(run_cli, tmp_path) -> None:
    cfg = SimConfig(logs_dir=None, udp_port_base=free_udp_pair(), **FAST_SIM)
    with Simulator(cfg) as sim:
        urls = sim.connection_urls()
        port = int(urls[0].rsplit(":", 1)[1])
        stop = threading.Event()
        _hb_sender(port, 3, stop)  # starts before lfscan listens: it may be heard first
        try:
            time.sleep(0.3)
            r = run_cli("rtl", "--leader", urls[0], "--follower", urls[1], "--out", tmp_path / "a")
            assert r.code == 1 and "more than one autopilot" in r.err and "1, 3" in r.err, r.err
            r = run_cli("rtl", "--leader", urls[0], "--follower", urls[1], "--leader-sysid", "1",
                        "--follower-sysid", "2", "--out", tmp_path / "b", "--json")  # fmt: skip
        finally:
            stop.set()
        assert r.code == 0, r.err
        res = r.json()
        assert res["leader"]["sysid"] == 1 and res["leader"]["rtl_confirmed"]
        assert res["links"]["leader"]["other_autopilots"] == [3]


def test_signing_refused_and_accepted_both_ways(run_cli, tmp_path) -> None:
    from lfscan_cli.mavlink_signing import key_from_passphrase, write_key_file

    key_a = write_key_file(tmp_path / "a.key", key_from_passphrase("pair secret"))
    key_b = write_key_file(tmp_path / "b.key", key_from_passphrase("someone else"))
    cfg = SimConfig(logs_dir=None, udp_port_base=free_udp_pair(), **FAST_SIM)
    with Simulator(cfg) as sim:
        urls = sim.connection_urls()
        # No key yet on the vehicles: put key A on both.
        r = run_cli("signing", "setup", *urls, "--signing-key", key_a, "--json")
        assert r.code == 0, r.err
        assert [v["signed_heartbeat"] for v in r.json()["vehicles"]] == [True, True]
        # lfscan unsigned: the vehicles ignore its commands (nothing changes mode).
        from lfscan_cli.flight.commands import rtl
        from lfscan_cli.mavlink_signing import load_key_file

        ids = {"leader_sysid": 1, "follower_sysid": 2, "connect_timeout_s": 3.0, "mode_timeout_s": 3.0}
        res = rtl(*urls, run_dir=tmp_path / "unsigned", **ids)
        assert (
            not res["ok"] and not res["leader"]["rtl_confirmed"] and "not confirmed" in res["leader"]["error"]
        )
        assert sim.link_stats(1).rejected_unsigned > 0
        # lfscan with another key: the vehicles' frames are refused (counted), nothing is sent.
        res = rtl(*urls, run_dir=tmp_path / "wrong", signing_key=load_key_file(key_b), **ids)
        assert not res["ok"] and "badly signed" in res["leader"]["error"], res["leader"]
        args = (
            "rtl",
            "--leader",
            urls[0],
            "--follower",
            urls[1],
            "--leader-sysid",
            "1",
            "--follower-sysid",
            "2",
        )
        # The same key: confirmed.
        r = run_cli(*args, "--signing-key", key_a, "--out", tmp_path / "signed", "--json")
        assert r.code == 0, r.err
        res = r.json()
        assert (
            res["ok"] and res["links"]["leader"]["signed"] and res["links"]["leader"]["unsigned_frames"] == 0
        )
        # Every frame lfscan sent is signed with key A (checked on the tlog).
        from lfscan_cli.mavlink_signing import SignedLink, Verdict

        checker = SignedLink(load_key_file(key_a))
        data = (tmp_path / "signed" / "flight.tlog").read_bytes()
        from lfscan_cli.flight.relay import FrameSplitter

        out = [fr for fr in FrameSplitter().feed(data) if fr[0] == 0xFD and fr[5] == 255]
        assert out and all(checker.verify(fr) in (Verdict.OK, Verdict.REPLAY) for fr in out)
        # The environment variable works as the option does.
        os.environ["LFSCAN_SIGNING_KEY"] = "passphrase:pair secret"
        try:
            r = run_cli(*args, "--out", tmp_path / "env")
        finally:
            del os.environ["LFSCAN_SIGNING_KEY"]
        assert r.code == 0, r.err


def test_signed_flight_on_a_signing_simulator(small_inputs, tmp_path) -> None:
    from lfscan_cli.mavlink_signing import key_from_passphrase

    inputs, _ = small_inputs
    key = key_from_passphrase("flight key")
    res, sim = _fly(inputs, tmp_path / "run", steps=2, signing_key=key)
    assert res.exit_code == 0, res.message
    assert (
        res.summary["links"]["leader"]["signed"] and res.summary["links"]["follower"]["unsigned_frames"] == 0
    )
    assert sim.link_stats(1).rejected_unsigned == 0 and sim.link_stats(2).rejected_signature == 0
    for k in (1, 2):
        assert truth_landed_at_launch(sim, k)[0]


def test_disk_full_mid_flight_returns_both_and_keeps_the_logs(small_inputs, tmp_path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    inputs, _ = small_inputs
    full = open("/dev/full", "ab", buffering=0)  # noqa: SIM115 - every write fails with ENOSPC

    def hook(k, mission, sim):
        if k == 0:
            # The disk is full from now on: every further write of both logs fails (errno 28).
            mission.links.hub.tlog._tlog._f = full
            mission.events._events._f = full

    try:
        res, sim = _fly(inputs, tmp_path / "run", steps=5, step_hook=hook)
    finally:
        full.close()
    assert res.exit_code == 1 and res.summary["end_reason"] == "log_write_failed", res.summary["message"]
    assert "No space left" in res.message or "No space left" in str(res.summary.get("log_write_error"))
    assert res.summary["steps"] < 5 and res.summary["landed"]
    for k in (1, 2):
        ok, dist = truth_landed_at_launch(sim, k)
        assert ok, (k, dist)
    run = tmp_path / "run"
    assert (run / "flight.tlog").stat().st_size > 1000 and json.loads((run / "summary.json").read_text())[
        "status"
    ] == "done"
    assert any(e["kind"] == "step" for e in read_events(run / "events.jsonl"))


def test_sigkill_mid_flight_embedded_simulator_lands_both_at_launch(run_cli, small_toml, tmp_path) -> None:
    """The embedded simulator's GCS failsafe (FS_GCS_ENABLE 1) returns both when lfscan is killed."""
    import signal
    import subprocess
    import sys

    import numpy as np
    import pymap3d

    from lfscan_cli.flight.report import run_status
    from lfscan_cli.world import World, save_world
    from tests.conftest import REPO_ROOT

    cfg = SimConfig(
        logs_dir=None, udp_port_base=free_udp_pair(), fs_gcs_enable=1, fs_gcs_timeout_s=2.0, **FAST_SIM
    )
    with Simulator(cfg) as sim:
        lat, lon, alt = sim.home_lla(1)
        olat, olon, _ = pymap3d.ned2geodetic(-24.0, -24.0, 0.0, lat, lon, alt)
        occ = np.zeros((16, 16, 8), dtype=bool)
        occ[:, :, 0] = True
        wpath = tmp_path / "site.npz"
        save_world(World(occupied=occ, voxel_m=3.0, origin_lla=(olat, olon, alt - 3.0)), wpath)
        urls = sim.connection_urls()
        run = tmp_path / "run"
        p = subprocess.Popen(
            [sys.executable, "-m", "lfscan_cli", "fly", "--leader", urls[0], "--follower", urls[1], "--world",
             str(wpath), "--baseline", "greedy", "--config", str(small_toml(steps=30)), "--yes", "--out", str(run)],
            cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and p.poll() is None:
                ev = run / "events.jsonl"
                if ev.exists() and sum(e["kind"] == "step" for e in read_events(ev)) >= 2:
                    break
                time.sleep(0.2)
            assert p.poll() is None, p.stderr.read()
            p.send_signal(signal.SIGKILL)
            p.wait(10)
        finally:
            if p.poll() is None:
                p.kill()
        assert run_status(run) == "killed"
        assert any(sim.vehicle(k).armed for k in (1, 2))  # nobody landed them yet
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not all(truth_landed_at_launch(sim, k)[0] for k in (1, 2)):
            time.sleep(0.5)
        for k in (1, 2):
            ok, dist = truth_landed_at_launch(sim, k)
            assert ok, f"vehicle {k}: {dist:.2f} m from launch, armed {sim.vehicle(k).armed}"
    # The killed run is analysable: its trajectory figure and the lag command read what was written.
    r = run_cli("plot", "trajectory", run)
    assert r.code == 0, r.err
    r = run_cli("latency", run, "--json")
    assert r.code in (0, 1) and "internal error" not in r.err, r.err
