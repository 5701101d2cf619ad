"""CPU load of the embedded simulator: N vehicles at the default telemetry rates, real time.

Measures the CPU time of the simulator thread itself (from /proc/self/task/TID/stat) and of the whole
process (which also drains the UDP ports like a client would) over a wall-clock window, while every
vehicle flies: GUIDED, armed, taking off and circling on position targets sent 14 times a second
(the follower loop's rate). Prints percent of one core against the target (10 % for 8 vehicles),
the GLOBAL_POSITION_INT rate the client received per vehicle (14 Hz configured) and the simulator's
own real-time factor (it warns when that falls: the events it emitted are printed).

    .venv/bin/python benchmarks/sim_cpu.py [--vehicles 8] [--seconds 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import os
import select
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mav

from lfscan_cli.sim import SimConfig, Simulator


def thread_cpu_s(tid: int) -> float:
    with open(f"/proc/self/task/{tid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    ticks = int(parts[11]) + int(parts[12])  # utime + stime
    return ticks / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=1, help="windows to measure; the median is reported")
    ap.add_argument("--port-base", type=int, default=24540)
    ap.add_argument("--target-pct", type=float, default=10.0, help="budget for the whole simulator thread")
    args = ap.parse_args()
    results = [measure(args) for _ in range(args.repeats)]
    n = args.vehicles
    pcts = sorted(r["thread_pct"] for r in results)
    med = pcts[len(pcts) // 2]
    print(
        f"simulator thread, {n} vehicles: median {med:.2f} % of one core over {len(pcts)} window(s) "
        f"{[round(p, 2) for p in pcts]} (target < {args.target_pct:g} %); ratio to target {med / args.target_pct:.2f}"
    )


def measure(args: argparse.Namespace) -> dict:
    n = args.vehicles
    events: list[dict] = []
    cfg = SimConfig(vehicles=n, udp_port_base=args.port_base, gps_warmup_s=1.0, logs_dir=None)
    socks = []
    for k in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", args.port_base + k))
        s.setblocking(False)
        socks.append(s)
    enc = [mav.MAVLink(None, srcSystem=250, srcComponent=190) for _ in range(n)]
    with Simulator(cfg, on_event=events.append) as sim:
        tid = sim.thread_id
        assert tid is not None
        peers: dict[int, tuple[str, int]] = {}
        received = [0] * n
        positions = [0] * n

        def drain(timeout: float) -> None:
            r, _, _ = select.select(socks, [], [], timeout)
            for s in r:
                k = socks.index(s)
                while True:
                    try:
                        data, addr = s.recvfrom(65535)
                    except BlockingIOError:
                        break
                    peers[k] = addr
                    received[k] += 1
                    # The message id of a MAVLink 2 frame: bytes 7..9 (one frame per datagram).
                    if (
                        len(data) > 9
                        and data[0] == 0xFD
                        and data[7] == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
                    ):
                        positions[k] += 1

        def send(k: int, msg) -> None:
            if k in peers:
                socks[k].sendto(msg.pack(enc[k]), peers[k])

        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            drain(0.05)
        for k in range(n):
            send(
                k, mav.MAVLink_command_long_message(k + 1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
            )
            send(
                k,
                mav.MAVLink_command_long_message(
                    k + 1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                ),
            )
            send(
                k,
                mav.MAVLink_command_long_message(k + 1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10),
            )
        cpu0_thread, cpu0_proc, t0 = thread_cpu_s(tid), time.process_time(), time.monotonic()
        received = [0] * n
        positions = [0] * n
        next_cmd = t0
        while time.monotonic() - t0 < args.seconds:
            now = time.monotonic()
            if now >= next_cmd:
                next_cmd += 1 / 14.0
                if next_cmd < time.monotonic():  # this client fell behind (many vehicles): do not burst
                    next_cmd = time.monotonic() + 1 / 14.0
                a = 0.2 * (now - t0)
                for k in range(n):
                    send(k, mav.MAVLink_set_position_target_local_ned_message(
                        0, k + 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000,
                        20 * math.cos(a), 20 * math.sin(a), -10, 0, 0, 0, 0, 0, 0, 0, 0,
                    ))  # fmt: skip
            drain(max(0.0, next_cmd - time.monotonic()))
        wall = time.monotonic() - t0
        thread_pct = 100 * (thread_cpu_s(tid) - cpu0_thread) / wall
        proc_pct = 100 * (time.process_time() - cpu0_proc) / wall
        flying = sum(sim.vehicle(k + 1).height_m > 5 for k in range(n))
        rtf = sim.real_time_factor
    for s in socks:
        s.close()
    pos_hz = sorted(p / wall for p in positions)
    print(
        f"window {wall:.1f} s, {flying}/{n} vehicles flying, packets received per vehicle per s: "
        f"median {sorted(received)[n // 2] / wall:.0f}; GLOBAL_POSITION_INT per vehicle: "
        f"min {pos_hz[0]:.1f} Hz, median {pos_hz[n // 2]:.1f} Hz (14 configured)"
    )
    print(
        f"simulator thread: {thread_pct:.2f} % of a core = {thread_pct / n:.2f} % per vehicle; "
        f"whole process (simulator + this client): {proc_pct:.2f} %; real-time factor {rtf}"
    )
    for e in events:
        print(f"simulator event: {e['event']}: {e['message']}")
    return {"thread_pct": thread_pct, "position_hz": pos_hz, "events": events}


if __name__ == "__main__":
    main()
