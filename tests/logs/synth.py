"""Synthetic logs for the tests: speed pairs with a known lag, tlogs, DataFlash logs, flight run folders.

Everything is generated from a seed; nothing binary is committed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.logs.dataflash import GPS_EPOCH_UNIX_S
from lfscan_cli.logs.dataflash_writer import DataFlashWriter
from lfscan_cli.logs.tlog_writer import TlogWriter

T0_UNIX_S = 1_760_000_000.0  # 2025-10-09, an arbitrary flight day


def smooth_velocity(rng: np.random.Generator, n_terms: int = 6):
    """A random smooth NED velocity field v(t) (m/s) made of sines with periods 1.5..20 s."""
    periods = rng.uniform(1.5, 20.0, size=(3, n_terms))
    amps = rng.uniform(0.2, 1.2, size=(3, n_terms)) * np.array([[1.0], [1.0], [0.3]])
    phases = rng.uniform(0, 2 * np.pi, size=(3, n_terms))
    base = np.array([1.5, -0.8, 0.1])

    def v(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        arg = 2 * np.pi * t[:, None, None] / periods[None] + phases[None]
        return base + (amps[None] * np.sin(arg)).sum(axis=2)

    return v


def sample_times(
    rng: np.random.Generator, t0: float, t1: float, rate_hz: float, jitter_s: float
) -> np.ndarray:
    """Nominally periodic sample times with uniform jitter, sorted and strictly increasing."""
    t = np.arange(t0, t1, 1.0 / rate_hz)
    t = t + rng.uniform(-jitter_s, jitter_s, t.size)
    t = np.unique(np.round(np.sort(t), 6))
    return t[(t >= t0) & (t <= t1)]


@dataclass
class PairSamples:
    lag_s: float
    leader_t: np.ndarray
    leader_vel: np.ndarray
    follower_t: np.ndarray
    follower_vel: np.ndarray


def make_pair(
    seed: int,
    lag_s: float,
    duration_s: float = 90.0,
    rate_hz: float = 14.0,
    jitter_s: float = 0.01,
    noise_m_s: float = 0.02,
    follower_start_offset_s: float = 0.0,
) -> PairSamples:
    """Leader velocity v(t) and follower velocity v(t - lag), sampled on UNIX-second clocks."""
    rng = np.random.default_rng(seed)
    v = smooth_velocity(rng)
    lt = sample_times(rng, T0_UNIX_S, T0_UNIX_S + duration_s, rate_hz, jitter_s)
    f0 = T0_UNIX_S + follower_start_offset_s
    ft = sample_times(rng, f0, f0 + duration_s, rate_hz, jitter_s)
    lv = v(lt - T0_UNIX_S) + rng.normal(0, noise_m_s, (lt.size, 3))
    fv = v(ft - T0_UNIX_S - lag_s) + rng.normal(0, noise_m_s, (ft.size, 3))
    return PairSamples(lag_s, lt, lv, ft, fv)


def _gpi(w: TlogWriter, sysid: int, t_unix: float, boot_ms: int, vel: np.ndarray, lla=(47.0, 15.0, 500.0)):
    vx, vy, vz = (int(np.clip(round(c * 100), -32768, 32767)) for c in vel)
    msg = w.mav(sysid).global_position_int_encode(
        boot_ms & 0xFFFFFFFF,
        int(round(lla[0] * 1e7)),
        int(round(lla[1] * 1e7)),
        int(round(lla[2] * 1e3)),
        int(round((lla[2] - 480.0) * 1e3)),
        vx,
        vy,
        vz,
        0,
    )
    w.send(t_unix, msg, sysid)


def write_pair_tlog(
    path: Path,
    pair: PairSamples,
    *,
    sysids=(1, 2),
    boot_offsets_s=(12.0, 345.0),
    attitude: bool = True,
    heartbeat: bool = True,
    mavlink1_follower: bool = False,
) -> Path:
    """A tlog with both vehicles' GLOBAL_POSITION_INT (receive-stamped), plus HEARTBEAT and ATTITUDE."""
    recs: list[tuple[float, int, str, object]] = []
    for sid, ts, vs, boot in (
        (sysids[0], pair.leader_t, pair.leader_vel, boot_offsets_s[0]),
        (sysids[1], pair.follower_t, pair.follower_vel, boot_offsets_s[1]),
    ):
        for t, v in zip(ts, vs, strict=True):
            recs.append((float(t), sid, "gpi", (int((t - T0_UNIX_S + boot) * 1000), v)))
        t0, t1 = ts[0], ts[-1]
        if heartbeat:
            for t in np.arange(t0, t1, 1.0):
                recs.append((float(t) + 0.003, sid, "hb", None))
        if attitude:
            for t in np.arange(t0, t1, 0.1):
                recs.append((float(t) + 0.001, sid, "att", int((t - T0_UNIX_S + boot) * 1000)))
    recs.sort(key=lambda r: r[0])
    with TlogWriter(path) as w:
        for t, sid, kind, data in recs:
            if kind == "gpi":
                _gpi(w, sid, t, data[0], data[1])
            elif kind == "hb":
                w.send(t, w.mav(sid).heartbeat_encode(2, 3, 81, 4, 4), sid)
            else:
                w.send(t, w.mav(sid).attitude_encode(data & 0xFFFFFFFF, 0.1, -0.05, 1.2, 0.0, 0.0, 0.01), sid)
    return path


def unix_to_gps(t_unix: np.ndarray, leap_s: float = 18.0) -> tuple[np.ndarray, np.ndarray]:
    g = np.asarray(t_unix, dtype=np.float64) - GPS_EPOCH_UNIX_S + leap_s
    week = np.floor(g / 604800.0)
    ms = np.round((g - week * 604800.0) * 1000.0)
    return week.astype(np.int64), ms.astype(np.int64)


def write_bin(
    path: Path,
    t_unix: np.ndarray,
    vel: np.ndarray,
    *,
    sysid: int,
    boot_unix_s: float,
    gps: bool = True,
    second_core: bool = True,
    gps_rate_hz: float = 5.0,
    params: dict[str, float] | None = None,
    gps_error_s: float = 0.0,
) -> Path:
    """A DataFlash log like ArduCopter's: PARM SYSID_THISMAV, MSG banner, XKF1 (cores 0, 1), GPS.

    `gps_error_s` is added to the GPS time written (a clock that maps boot time to the wrong GPS base,
    like a second ArduPilot SITL instance); `params` are logged besides SYSID_THISMAV.
    """
    with DataFlashWriter(path) as w:
        w.write_msg("ArduCopter V4.5.7 (synthetic)")
        w.write_param("SYSID_THISMAV", sysid)
        for k, v in (params or {}).items():
            w.write_param(k, v)
        events: list[tuple[float, str, dict]] = []
        for t, v in zip(t_unix, vel, strict=True):
            us = int(round((t - boot_unix_s) * 1e6))
            events.append((t, "XKF1", dict(TimeUS=us, C=0, VN=v[0], VE=v[1], VD=v[2])))
            if second_core:
                events.append((t, "XKF1", dict(TimeUS=us, C=1, VN=v[0] + 5, VE=v[1] - 5, VD=v[2])))
        if gps:
            tg = np.arange(t_unix[0], t_unix[-1], 1.0 / gps_rate_hz)
            wk, ms = unix_to_gps(tg + gps_error_s)
            for t, a, b in zip(tg, wk, ms, strict=True):
                us = int(round((t - boot_unix_s) * 1e6))
                events.append(
                    (
                        t,
                        "GPS",
                        dict(TimeUS=us, I=0, Status=3, GMS=int(b), GWk=int(a), Lat=47.0, Lng=15.0, Alt=500.0),
                    )
                )
        events.sort(key=lambda e: e[0])
        for _, name, vals in events:
            w.write(name, **vals)
    return path


# ---------------------------------------------------------------------------------------------
# A flight run folder: leader steps, a 14 Hz follower loop, first-order vehicle dynamics.


@dataclass
class RunTruth:
    """What the generator put into the run (seconds)."""

    processing_s: float
    uplink_s: float
    reaction_s: float
    downlink_s: float

    @property
    def send_to_act_s(self) -> float:
        """Command sent -> follower's velocity starts to change, as seen in its received telemetry."""
        return self.uplink_s + self.reaction_s + self.downlink_s


def write_run_folder(
    folder: Path,
    *,
    seed: int = 0,
    steps: int = 12,
    step_period_s: float = 5.0,
    step_m: float = 4.0,
    telemetry_hz: float = 14.0,
    loop_hz: float = 14.0,
    processing_s: float = 0.012,
    uplink_s: float = 0.008,
    reaction_s: float = 0.04,
    downlink_s: float = 0.01,
    tau_s: float = 0.25,
    gain_1_s: float = 1.2,
    vmax_m_s: float = 3.0,
    orbit_steps: tuple[int, ...] = (),
) -> RunTruth:
    """A run folder (flight.tlog + events.jsonl) from a small simulation of the leader-follower loop."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    dt = 0.002
    duration = 2.0 + steps * step_period_s + 2.0
    n = int(duration / dt)
    offset = np.array([0.0, 6.0, 0.0])
    dirs = [np.array(d, float) for d in ([1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, -1], [0, 0, 1])]
    names = ["north", "east", "south", "west", "up", "down"]

    pos = {1: np.array([0.0, 0.0, -10.0]), 2: np.array([0.0, 6.0, -10.0])}
    vel = {1: np.zeros(3), 2: np.zeros(3)}
    active_target = {1: pos[1].copy(), 2: pos[2].copy()}
    pending: dict[int, list[tuple[float, np.ndarray]]] = {1: [], 2: []}
    events: list[dict] = []
    tlog_recs: list[tuple[float, int, int, np.ndarray, np.ndarray]] = []  # recv t, sysid, boot ms, vel, pos
    last_leader_rx: tuple[float, np.ndarray] | None = None
    tel_due = {1: 0.0, 2: 0.003}
    loop_due = 0.05
    step_times = [2.0 + k * step_period_s for k in range(steps)]
    leader_goal = pos[1].copy()
    k_step = 0
    in_flight_rx: list[tuple[float, np.ndarray]] = []  # leader telemetry on its way to the ground

    for i in range(n):
        t = i * dt
        tu = T0_UNIX_S + t
        if k_step < steps and t >= step_times[k_step] and k_step in orbit_steps:
            # Orbit clockwise by 45 degrees: only the follower's offset changes (its target jumps).
            c, s_ = np.cos(np.pi / 4), np.sin(np.pi / 4)
            offset = np.array([c * offset[0] - s_ * offset[1], s_ * offset[0] + c * offset[1], offset[2]])
            events.append({"t_unix_s": tu, "kind": "orbit", "direction": "cw", "step": k_step})
            k_step += 1
        if k_step < steps and t >= step_times[k_step]:
            j = int(rng.integers(0, 4))
            leader_goal = leader_goal + dirs[j] * step_m
            events.append(
                {
                    "t_unix_s": tu,
                    "kind": "leader_target",
                    "sysid": 1,
                    "step": k_step,
                    "action": names[j],
                    "north_m": float(leader_goal[0]),
                    "east_m": float(leader_goal[1]),
                    "down_m": float(leader_goal[2]),
                }
            )
            pending[1].append((t + uplink_s + reaction_s, leader_goal.copy()))
            k_step += 1
        for sid in (1, 2):
            while pending[sid] and pending[sid][0][0] <= t:
                active_target[sid] = pending[sid].pop(0)[1]
            err = active_target[sid] - pos[sid]
            vcmd = gain_1_s * err
            sp = np.linalg.norm(vcmd)
            if sp > vmax_m_s:
                vcmd *= vmax_m_s / sp
            vel[sid] = vel[sid] + (vcmd - vel[sid]) * (dt / tau_s)
            pos[sid] = pos[sid] + vel[sid] * dt
            if t >= tel_due[sid]:
                tel_due[sid] += 1.0 / telemetry_hz
                rx = tu + downlink_s + rng.uniform(0, 0.004)
                tlog_recs.append((rx, sid, int(t * 1000) + 5000 * sid, vel[sid].copy(), pos[sid].copy()))
                if sid == 1:
                    in_flight_rx.append((rx, pos[1].copy()))
        while in_flight_rx and in_flight_rx[0][0] <= tu:
            last_leader_rx = in_flight_rx.pop(0)
        if t >= loop_due:
            loop_due += 1.0 / loop_hz
            if last_leader_rx is not None:
                sample_t, lpos = last_leader_rx
                target = lpos + offset
                send = tu + processing_s
                events.append(
                    {
                        "t_unix_s": send,
                        "kind": "follower_target",
                        "sysid": 2,
                        "leader_sample_t_unix_s": sample_t,
                        "north_m": float(target[0]),
                        "east_m": float(target[1]),
                        "down_m": float(target[2]),
                    }
                )
                pending[2].append((t + processing_s + uplink_s + reaction_s, target))
    tlog_recs.sort(key=lambda r: r[0])
    with TlogWriter(folder / "flight.tlog") as w:
        for rx, sid, boot_ms, v, p in tlog_recs:
            lat = 47.0 + p[0] / 111_111.0
            lon = 15.0 + p[1] / (111_111.0 * np.cos(np.radians(47.0)))
            _gpi(w, sid, rx, boot_ms, v, (lat, lon, 500.0 - p[2]))
    events.sort(key=lambda e: e["t_unix_s"])
    with open(folder / "events.jsonl", "w") as f:
        for e in events:
            f.write(json.dumps(e) + "\n")
    return RunTruth(processing_s, uplink_s, reaction_s, downlink_s)
