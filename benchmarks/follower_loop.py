"""lfscan's own share of the follower lag: leader position received -> follower target sent.

Flies a short mission on the embedded simulator (small world, mirror mode: every leader position
triggers a follower target) and measures, over the whole flight:

- in-process: MAVSDK callback of the leader's GLOBAL_POSITION_INT -> the follower's
  SET_POSITION_TARGET_GLOBAL_INT handed to MAVSDK (what summary.json reports as loop_latency);
- on the wire: the relay's tlog stamp of that leader frame -> the relay's stamp of the target frame
  (adds MAVSDK's parsing, callback dispatch and sending: everything lfscan adds between two packets).

The peer is the loop a user would write with pymavlink: recv_match(GLOBAL_POSITION_INT) from the
leader, the same offset and pymap3d conversion, SET_POSITION_TARGET_GLOBAL_INT to the follower,
timed from the message's arrival to the send, against the same simulator. Printed next to the
paper's 70 ms command propagation.

Run: .venv/bin/python benchmarks/follower_loop.py [--steps 8] [--peer-s 20]
"""

from __future__ import annotations

import argparse
import json
import socket
import tempfile
import time
from pathlib import Path

import numpy as np


def free_pair() -> int:
    for _ in range(200):
        a, b = (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM),
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM),
        )
        try:
            a.bind(("0.0.0.0", 0))
            p = a.getsockname()[1]
            b.bind(("0.0.0.0", p + 1))
            return p
        except OSError:
            continue
        finally:
            a.close()
            b.close()
    raise RuntimeError("no free port pair")


FAST = dict(speed_m_s=8.0, speed_up_m_s=4.0, speed_down_m_s=4.0, accel_m_s2=6.0, accel_z_m_s2=4.0,
            land_speed_m_s=2.0, land_alt_low_m=2.0, rtl_loiter_s=0.0, land_disarm_s=0.3, gps_warmup_s=0.5)  # fmt: skip


def lfscan_flight(steps: int, run: Path) -> dict:
    from lfscan_cli.env.config import EnvConfig
    from lfscan_cli.flight.fly import FlightInputs, fly_sitl
    from lfscan_cli.flight.mission import FlightConfig
    from lfscan_cli.rl.policy import make_baseline
    from lfscan_cli.world import WorldConfig, generate_world

    wc = WorldConfig(size_n_vox=12, size_e_vox=12, size_u_vox=8, voxel_m=3.0, hill_height_vox=2.0,
                     tree_density=0.02, building_density=0.0, clear_top_vox=3)  # fmt: skip
    ec = EnvConfig(world=wc, window_vox=5, spacing_vox=2, coarse_blocks=(2, 2, 2))
    inputs = FlightInputs(
        generate_world(wc, 0), ec, make_baseline("lawnmower", ec, 0), {"policy": "lawnmower"}
    )
    res = fly_sitl(inputs, run, seed=1, sim_overrides={**FAST, "udp_port_base": free_pair()},
                   config=FlightConfig(max_steps=steps, follower_mode="mirror"))  # fmt: skip
    return res.summary


def wire_latency(run: Path) -> np.ndarray:
    """Relay stamps: leader GPI frame (matched by time_boot_ms) -> the follower target frame it caused."""
    from pymavlink import mavutil

    from lfscan_cli.flight.runlog import read_events

    gpi: dict[int, float] = {}
    targets: dict[tuple[int, int, int], list[float]] = {}
    conn = mavutil.mavlink_connection(str(run / "flight.tlog"))
    while (m := conn.recv_match(type=["GLOBAL_POSITION_INT", "SET_POSITION_TARGET_GLOBAL_INT"])) is not None:
        if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1:
            gpi.setdefault(m.time_boot_ms, m._timestamp)
        elif m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" and m.target_system == 2:
            targets.setdefault((m.lat_int, m.lon_int, int(round(m.alt * 100))), []).append(m._timestamp)
    out = []
    for e in read_events(run / "events.jsonl"):
        if e["kind"] != "follower_target" or not e.get("triggered"):
            continue
        t_rx = gpi.get(e.get("leader_time_boot_ms"))
        key = (int(round(e["lat_deg"] * 1e7)), int(round(e["lon_deg"] * 1e7)), int(round(e["alt_m"] * 100)))
        cands = [t for t in targets.get(key, []) if t_rx is not None and 0 <= t - t_rx < 1.0]
        if t_rx is not None and cands:
            out.append(min(cands) - t_rx)
    return np.asarray(out)


def pymavlink_peer(duration_s: float) -> np.ndarray:
    """The same loop written with pymavlink against the embedded simulator (vehicles on the ground)."""
    import pymap3d
    from pymavlink import mavutil

    from lfscan_cli.sim.config import SimConfig
    from lfscan_cli.sim.simulator import Simulator

    port = free_pair()
    lat_s = []
    with Simulator(
        SimConfig(logs_dir=None, udp_port_base=port, rates_hz={"GLOBAL_POSITION_INT": 20.0}, **FAST)
    ):
        lead = mavutil.mavlink_connection(f"udpin:0.0.0.0:{port}", source_system=255, source_component=190)
        foll = mavutil.mavlink_connection(
            f"udpin:0.0.0.0:{port + 1}", source_system=255, source_component=190
        )
        foll.wait_heartbeat(timeout=10)
        lead.wait_heartbeat(timeout=10)
        o = (47.0, 8.0, 400.0)
        end = time.time() + duration_s
        while time.time() < end:
            m = lead.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1.0)
            if m is None:
                continue
            t_rx = time.time()
            n, e, d = pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *o)
            lat, lon, alt = pymap3d.ned2geodetic(n + 6.0, e, d, *o)
            foll.mav.set_position_target_global_int_send(0, foll.target_system, 1, 5, 3576, int(lat * 1e7), int(lon * 1e7),
                                                          alt, 0, 0, 0, 0, 0, 0, 0, 0)  # fmt: skip
            lat_s.append(time.time() - t_rx)
        lead.close()
        foll.close()
    return np.asarray(lat_s)


def stats(a: np.ndarray) -> str:
    if a.size == 0:
        return "no samples"
    return f"median {np.median(a) * 1e3:6.2f} ms  p95 {np.percentile(a, 95) * 1e3:6.2f} ms  (n={a.size})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--peer-s", type=float, default=20.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        s = lfscan_flight(args.steps, run)
        wire = wire_latency(run)
    loop = s["loop_latency"]
    peer = pymavlink_peer(args.peer_s)
    print(
        f"flight: {s['steps']} steps, {s['mission_s']:.1f} s mission, follower loop {loop.get('rate_hz', 0):.1f} Hz"
    )
    print(
        f"lfscan in-process (callback -> send):   median {loop['median_ms']:6.2f} ms  p95 {loop['p95_ms']:6.2f} ms  (n={loop['samples']})"
    )
    print(f"lfscan on the wire (relay rx -> tx):    {stats(wire)}")
    print(f"pymavlink peer loop (recv -> send):     {stats(peer)}")
    if wire.size and peer.size:
        print(f"ratio lfscan wire / pymavlink peer (median): {np.median(wire) / np.median(peer):.2f}")
        print(f"ratio paper 70 ms / lfscan wire (median):    {70.0 / (np.median(wire) * 1e3):.0f}x")
    print(json.dumps({"lfscan_loop": loop, "wire_ms": {"median": float(np.median(wire) * 1e3) if wire.size else None,
                      "p95": float(np.percentile(wire, 95) * 1e3) if wire.size else None}}, default=str))  # fmt: skip


if __name__ == "__main__":
    main()
