"""CPU load of the embedded simulator: two vehicles at the default telemetry rates, real time.

Measures the CPU time of the simulator thread itself (from /proc/self/task/TID/stat) and of the whole
process (which also drains the UDP ports like a client would) over a wall-clock window, while both
vehicles fly: GUIDED, armed, taking off and circling on position targets sent 14 times a second
(the follower loop's rate). Prints percent of one core, per vehicle, against the 5 % target.

    .venv/bin/python benchmarks/sim_cpu.py [--seconds 20]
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
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--port-base", type=int, default=24540)
    args = ap.parse_args()
    n = 2
    cfg = SimConfig(vehicles=n, udp_port_base=args.port_base, gps_warmup_s=1.0, logs_dir=None)
    socks = []
    for k in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", args.port_base + k))
        s.setblocking(False)
        socks.append(s)
    enc = [mav.MAVLink(None, srcSystem=250, srcComponent=190) for _ in range(n)]
    with Simulator(cfg) as sim:
        tid = sim.thread_id
        assert tid is not None
        peers: dict[int, tuple[str, int]] = {}
        received = [0] * n

        def drain(timeout: float) -> None:
            r, _, _ = select.select(socks, [], [], timeout)
            for s in r:
                k = socks.index(s)
                while True:
                    try:
                        _, addr = s.recvfrom(65535)
                    except BlockingIOError:
                        break
                    peers[k] = addr
                    received[k] += 1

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
        next_cmd = t0
        while time.monotonic() - t0 < args.seconds:
            now = time.monotonic()
            if now >= next_cmd:
                next_cmd += 1 / 14.0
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
        flying = [sim.vehicle(k + 1).height_m > 5 for k in range(n)]
    for s in socks:
        s.close()
    print(
        f"window {wall:.1f} s, {n} vehicles flying: {flying}, packets received per vehicle per s: "
        f"{[round(r / wall) for r in received]}"
    )
    print(
        f"simulator thread: {thread_pct:.2f} % of a core = {thread_pct / n:.2f} % per vehicle (target < 5 %)"
    )
    print(f"ratio to the 5 % per-vehicle budget: {thread_pct / n / 5.0:.2f}")
    print(f"whole process (simulator + this client): {proc_pct:.2f} % of a core")


if __name__ == "__main__":
    main()
