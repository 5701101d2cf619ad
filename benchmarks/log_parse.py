"""Velocity extraction speed: lfscan's readers against pymavlink on the same generated logs, same run.

    .venv/bin/python benchmarks/log_parse.py [--minutes 30] [--repeats 5] [--keep DIR]

Generates (in a temporary folder, or DIR with --keep):
- a two-vehicle tlog: per vehicle GLOBAL_POSITION_INT 14 Hz, ATTITUDE 10 Hz, HEARTBEAT and SYS_STATUS
  1 Hz (MAVLink 2, receive-stamped), the follower's velocity the leader's 1.3 s later;
- a DataFlash log: XKF1 25 Hz on two EKF cores, ATT 25 Hz, IMU 50 Hz, BARO 10 Hz, GPS 5 Hz.

Times (median of --repeats; wall and process CPU time, the latter steadier on a busy machine):
- tlog: lfscan `read_tlog(types={"GLOBAL_POSITION_INT"})` + vx/vy/vz arrays per vehicle, against
  pymavlink `mavutil.mavlink_connection(tlog)` with a `recv_match(type="GLOBAL_POSITION_INT")` loop;
- bin: lfscan `read_bin(types={"XKF1"})` core-0 VN/VE/VD, against pymavlink `DFReader_binary` with a
  `recv_match(type="XKF1")` loop;
- the whole `lfscan latency pair.tlog --json` as a subprocess (wall time, interpreter start included).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lfscan_cli.logs.dataflash_writer import DataFlashWriter  # noqa: E402
from lfscan_cli.logs.tlog_writer import TlogWriter  # noqa: E402

T0 = 1_760_000_000.0
LAG_S = 1.3


def velocity(t: np.ndarray) -> np.ndarray:
    """A smooth NED velocity (m/s) for the benchmark flight."""
    return np.stack(
        [
            2.0 * np.sin(2 * np.pi * t / 37.0) + 0.7 * np.sin(2 * np.pi * t / 5.3),
            1.5 * np.cos(2 * np.pi * t / 23.0) + 0.4 * np.sin(2 * np.pi * t / 3.1),
            0.3 * np.sin(2 * np.pi * t / 11.0),
        ],
        axis=-1,
    )


def make_tlog(path: Path, seconds: float) -> int:
    rng = np.random.default_rng(0)
    recs: list[tuple[float, int, str, float]] = []
    for sid, lag, start in ((1, 0.0, 0.0), (2, LAG_S, 0.013)):
        for rate, kind in ((14.0, "gpi"), (10.0, "att"), (1.0, "hb"), (1.0, "sys")):
            ts = np.arange(start, seconds, 1.0 / rate) + rng.uniform(
                0, 0.004, int(np.ceil((seconds - start) * rate))
            )
            recs += [(float(t), sid, kind, lag) for t in ts]
    recs.sort()
    path.unlink(missing_ok=True)  # the writer appends; a --keep folder from an earlier run is rewritten
    with TlogWriter(path) as w:
        for t, sid, kind, lag in recs:
            m = w.mav(sid)
            boot_ms = int(t * 1000) + 1000 * sid
            if kind == "gpi":
                v = velocity(np.array([t - lag]))[0] * 100
                msg = m.global_position_int_encode(
                    boot_ms, 470000000, 150000000, 500000, 20000, int(v[0]), int(v[1]), int(v[2]), 9000
                )
            elif kind == "att":
                msg = m.attitude_encode(boot_ms, 0.1, -0.05, 1.2, 0.01, 0.02, 0.03)
            elif kind == "hb":
                msg = m.heartbeat_encode(2, 3, 81, 4, 4)
            else:
                msg = m.sys_status_encode(1, 1, 1, 500, 12000, 1500, 80, 0, 0, 0, 0, 0, 0)
            w.send(T0 + t, msg, sid)
    return len(recs)


def make_bin(path: Path, seconds: float) -> int:
    n = 0
    with DataFlashWriter(path) as w:
        w.write_msg("ArduCopter V4.5.7 (benchmark)")
        w.write_param("SYSID_THISMAV", 1)
        w.add_format("IMU", "QBIfffffff", "TimeUS,I,EG,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,T")
        w.add_format("BARO", "QBfffc", "TimeUS,I,Alt,Press,Temp,CRt")
        for k in range(int(seconds * 50)):
            t = k / 50.0
            us = int(t * 1e6)
            w.write(
                "IMU", TimeUS=us, I=0, GyrX=0.01, GyrY=0.02, GyrZ=0.03, AccX=0.1, AccY=0.2, AccZ=-9.8, T=40
            )
            n += 1
            if k % 2 == 0:
                v = velocity(np.array([t]))[0]
                w.write("XKF1", TimeUS=us, C=0, VN=v[0], VE=v[1], VD=v[2], Roll=1.0)
                w.write("XKF1", TimeUS=us + 50, C=1, VN=v[0], VE=v[1], VD=v[2], Roll=1.0)
                w.write("ATT", TimeUS=us + 80, Roll=1.0, Pitch=2.0, Yaw=90.0)
                n += 3
            if k % 5 == 0:
                w.write("BARO", TimeUS=us + 90, I=0, Alt=20.0, Press=101000.0, Temp=20.0)
                n += 1
            if k % 10 == 0:
                g = T0 + t - 315_964_800 + 18
                wk = int(g // 604800)
                w.write("GPS", TimeUS=us + 100, I=0, Status=3, GMS=int(round((g - wk * 604800) * 1000)), GWk=wk,
                        Lat=47.0, Lng=15.0, Alt=500.0)  # fmt: skip
                n += 1
    return n


def lfscan_tlog(path: Path) -> int:
    from lfscan_cli.logs.tlog import read_tlog

    d = read_tlog(path, types={"GLOBAL_POSITION_INT"})
    n = 0
    for sid in (1, 2):
        s = d.get(sid, "GLOBAL_POSITION_INT")
        vel = np.stack([s["vx"], s["vy"], s["vz"]], axis=1) * 0.01
        n += vel.shape[0]
    return n


def pymavlink_tlog(path: Path) -> int:
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out: dict[int, list] = {1: [], 2: []}
    while True:
        msg = m.recv_match(type="GLOBAL_POSITION_INT")
        if msg is None:
            break
        out.setdefault(msg.get_srcSystem(), []).append(
            (msg._timestamp, msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
        )
    return sum(len(v) for v in out.values())


def lfscan_bin(path: Path) -> int:
    from lfscan_cli.logs.dataflash import read_bin

    x = read_bin(path, types={"XKF1"}).get("XKF1")
    c0 = x["C"] == 0
    vel = np.stack([x["VN"][c0], x["VE"][c0], x["VD"][c0]], axis=1)
    return vel.shape[0]


def pymavlink_bin(path: Path) -> int:
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path))
    out = []
    while True:
        m = r.recv_match(type="XKF1")
        if m is None:
            break
        if m.C == 0:
            out.append((m.TimeUS, m.VN, m.VE, m.VD))
    return len(out)


def timed(fn, path: Path, repeats: int) -> tuple[float, float, int]:
    """Median wall and CPU seconds over `repeats` calls (CPU time is steadier on a shared machine)."""
    walls, cpus, n = [], [], 0
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        n = fn(path)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), n


def report(what: str, ours: tuple[float, float, int], peer: tuple[float, float, int]) -> None:
    (lw, lc, _), (pw, pc, _) = ours, peer
    print(
        f"{what}: lfscan {lw * 1e3:.1f} ms wall / {lc * 1e3:.1f} ms CPU, pymavlink {pw * 1e3:.1f} ms wall / "
        f"{pc * 1e3:.1f} ms CPU, ratio {pw / lw:.1f}x wall, {pc / lc:.1f}x CPU"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--keep", type=Path, default=None, help="write the logs here and keep them")
    args = ap.parse_args()
    seconds = args.minutes * 60
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        tlog, binf = folder / "pair.tlog", folder / "vehicle.bin"
        t = time.perf_counter()
        nt = make_tlog(tlog, seconds)
        nb = make_bin(binf, seconds)
        print(f"generated {tlog.name}: {nt} messages, {tlog.stat().st_size / 1e6:.1f} MB; "
              f"{binf.name}: {nb} records, {binf.stat().st_size / 1e6:.1f} MB ({time.perf_counter() - t:.1f} s)")  # fmt: skip

        # warm imports on both sides so neither pays them inside the timing
        lfscan_tlog(tlog)
        lfscan_bin(binf)
        import pymavlink.DFReader  # noqa: F401
        from pymavlink import mavutil  # noqa: F401

        rep_peer = max(1, min(3, args.repeats))
        ours, peer = timed(lfscan_tlog, tlog, args.repeats), timed(pymavlink_tlog, tlog, rep_peer)
        assert ours[2] == peer[2], (ours[2], peer[2])
        report(f"tlog GLOBAL_POSITION_INT x{ours[2]}", ours, peer)
        ours, peer = timed(lfscan_bin, binf, args.repeats), timed(pymavlink_bin, binf, rep_peer)
        assert ours[2] == peer[2], (ours[2], peer[2])
        report(f"bin  XKF1 core 0 x{ours[2]}", ours, peer)

        walls = []
        for _ in range(3):
            t = time.perf_counter()
            out = subprocess.run(
                [sys.executable, "-m", "lfscan_cli", "latency", str(tlog), "--json"],
                capture_output=True,
                text=True,
                cwd=ROOT,
                check=False,
            )
            walls.append(time.perf_counter() - t)
            if out.returncode != 0:
                sys.exit(f"lfscan latency failed: {out.stderr.strip()}")
        import json

        lat = json.loads(out.stdout)["latency_s"]
        print(f"lfscan latency {tlog.name} --json: wall {statistics.median(walls):.2f} s (median of 3), "
              f"latency {lat:.4f} s (true {LAG_S} s)")  # fmt: skip


if __name__ == "__main__":
    main()
