"""The real ArduPilot SITL (ArduCopter 4.7 `arducopter`): lfscan flies it as it is.

Runs whenever a binary is found: $LFSCAN_ARDUCOPTER, `<project root>/../shared/ardupilot/arducopter`
or /work/shared/ardupilot/arducopter (CI runs a clean clone somewhere else, so all three are looked
at); skipped with the reason otherwise. Every SITL instance here gets free instance numbers (ports),
so these tests can run beside other flights.

- `lfscan fly --sitl --sitl-binary` (lfscan starts the two instances) with the shipped policy, mirror;
- two instances started by the test (`pair`), flown by `lfscan fly --leader/--follower`: the shipped
  policy in predictive mode and a baseline in mirror mode, then `orbit` and `rtl` on the hovering pair,
  then a flight whose lfscan is SIGKILLed: both vehicles must land at launch on their own (their GCS
  failsafe, FS_GCS_ENABLE 1 in lfscan's parameter file).

Flights are a few steps each; the module adds about 5-6 minutes to CI (measured in the report).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.flight.launch import choose_launch
from lfscan_cli.flight.runlog import read_events
from lfscan_cli.flight.safety import Shield
from lfscan_cli.flight.sitl import ArduCopterPair, SitlProcess, free_instances
from tests.conftest import NO_ARDUCOPTER, REPO_ROOT, arducopter_binary

pytestmark = [pytest.mark.slow, pytest.mark.sitl]

BINARY = arducopter_binary()
if BINARY is None:
    pytest.skip(NO_ARDUCOPTER, allow_module_level=True)

LOCK = Path("/tmp/lfscan-sitl-ports.lock")
GAS_TOML = REPO_ROOT / "examples" / "gas" / "plume_fly.toml"
PLUME_POLICY = REPO_ROOT / "policies" / "plume"  # observes gas: flies on the live features of --gas


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO_ROOT)}


def _lfscan(*args: str, cwd: Path, timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lfscan_cli", *map(str, args)],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def _policy_world():
    from lfscan_cli.flight.request import default_policy_dir
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.world import generate_world

    pol = load_policy(default_policy_dir())
    return generate_world(pol.env_config.world, 0), pol.env_config


# The test-started pair lands faster than lfscan's defaults (no loiter over home, 1.5 m/s descent
# down to 3 m): CI time only; `lfscan fly --sitl-binary` keeps ArduCopter's landing as it is.
FAST_LANDING = {"RTL_LOITER_TIME": 0, "LAND_SPEED": 150, "LAND_ALT_LOW": 300, "WPNAV_SPEED_DN": 300}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """Two SITL instances started by the test at the shipped policy's seed-0 launch columns, and, in
    the background, `lfscan fly --sitl --sitl-binary` (its own two instances; checked by the last test).

    Each instance is connected to once at start (SITL waits for its first connection before it runs),
    so they warm up (GPS, EKF: ~45 s) while other tests run.
    """
    from pymavlink import mavutil

    from lfscan_cli.flight.sitl import SITL_DEFAULT_PARAMS

    world, env_cfg = _policy_world()
    launch = choose_launch(world, int(env_cfg.spacing_vox), 0, Shield(world), 1)
    d = tmp_path_factory.mktemp("sitl-pair")
    homes = ArduCopterPair(str(BINARY), world, launch, int(env_cfg.spacing_vox), d).homes()
    with LOCK.open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        inst = free_instances(2, start=30)
        vehicles = [
            SitlProcess(str(BINARY), d / f"v{k}", instance=i, sysid=k + 1, home=h,
                        params={**SITL_DEFAULT_PARAMS, **FAST_LANDING})
            for k, (i, h) in enumerate(zip(inst, homes, strict=True))
        ]  # fmt: skip
        for v in vehicles:
            v.start()
    bg_run = d / "sitl-binary-run"
    bg = subprocess.Popen(
        [sys.executable, "-m", "lfscan_cli", "fly", "--sitl", "--sitl-binary", str(BINARY), "--max-steps", "3",
         "--policy", str(PLUME_POLICY), "--follower-mode", "mirror", "--gas", str(GAS_TOML), "--out", str(bg_run),
         "--json"],
        cwd=d, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        for v in vehicles:
            v.check_started()
            c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{5760 + 10 * v.instance}", source_system=254)
            assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=20) is not None
            c.close()
        yield [v.url for v in vehicles], world, (bg, bg_run, time.monotonic())
    finally:
        for v in vehicles:
            v.stop()
        if bg.poll() is None:
            bg.terminate()
            bg.wait(60)


def _summary(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())


def _check_flight(run: Path, r: subprocess.CompletedProcess, steps: int, mode: str) -> dict:
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["steps"] == steps and s["landed"] is True and s["follower_mode"] == mode, s
    assert s["targets_audit"]["outside_volume"] == 0 and s["targets_audit"]["in_occupied"] == 0
    for role in ("leader", "follower"):
        assert s["vehicles"][role]["distance_from_launch_m"] < 1.0, s["vehicles"]
    with np.load(run / "coverage.npz") as z:
        for role in ("leader", "follower"):
            lla = z[f"{role}_lla"]
            # ArduPilot sends lat = lon = 0 before its GPS fix: none of it in the tracks.
            assert len(lla) > 50 and not np.any((lla[:, 0] == 0) & (lla[:, 1] == 0))
            assert np.abs(z[f"{role}_ned_m"][:, :2]).max() < 1000.0
    # The lag in the summary is the analysis layer's, as `lfscan latency RUN` computes it (run_lag).
    from lfscan_cli.analysis.run_lag import run_lag_summary

    lag = run_lag_summary(run)
    assert lag.get("latency_s") == s["follower_lag_s"] and s["lag"]["method"].startswith("lfscan latency RUN")
    kinds = [e["kind"] for e in read_events(run / "events.jsonl")]
    assert "gcs_failsafe" in kinds
    return s


def test_fly_test_started_sitl_policy_predictive_then_baseline_mirror(pair, tmp_path) -> None:
    (leader, follower), world, _ = pair
    from lfscan_cli.world import save_world

    wfile = tmp_path / "world.npz"
    save_world(world, wfile)
    for name, extra, mode in (
        ("policy", (), "predictive"),
        ("baseline", ("--baseline", "lawnmower", "--world", wfile), "mirror"),
    ):
        run = tmp_path / name
        t0 = time.monotonic()
        r = _lfscan("fly", "--leader", leader, "--follower", follower, "--yes", "--max-steps", "3",
                    "--follower-mode", mode, *extra, "--out", run, "--json", cwd=tmp_path)  # fmt: skip
        s = _check_flight(run, r, 3, mode)
        assert s["leader"]["sysid"] == 1 and s["follower"]["sysid"] == 2
        print(
            f"{name} {mode}: {time.monotonic() - t0:.0f} s, lag {s['follower_lag_s']}, mission {s['mission_s']:.1f} s"
        )


def _take_off_both(urls: list[str], tmp_path: Path, alt_m: float = 10.0) -> None:
    from lfscan_cli.flight.link import LinkHub
    from lfscan_cli.flight.runlog import TlogWriter

    tlog = TlogWriter(tmp_path / "setup.tlog")
    hub = LinkHub(tlog)
    try:
        links = [hub.connect(u, name=f"v{k}", sysid=k, timeout_s=20) for k, u in enumerate(urls, start=1)]
        for link in links:
            link.request_streams()
            link.wait_until(lambda s, lk=link: lk.not_ready(s) is None, 120, "ready to arm")
            link.set_mode("GUIDED")
            for _ in range(40):
                try:
                    link.arm()
                    break
                except Exception:  # noqa: BLE001 - pre-arm checks clear by themselves
                    link.wait_update(0.5)
            link.takeoff(alt_m)
        for link in links:
            link.wait_until(lambda s: s.rel_alt_m > alt_m - 0.5 and abs(s.vd_m_s) < 0.3, 60, "takeoff")
    finally:
        hub.close()
        tlog.close()


class GcsHeartbeats:
    """A second ground station on each vehicle's SERIAL1 (TCP 5762 + 10 N) sending heartbeats as
    system 255: between two lfscan commands the vehicles' GCS failsafe (5 s) must not fire."""

    def __init__(self, urls: list[str]) -> None:
        import threading

        from pymavlink import mavutil

        self.conns = []
        for u in urls:
            host, port = u.split("://")[1].rsplit(":", 1)
            self.conns.append(mavutil.mavlink_connection(f"tcp:{host}:{int(port) + 2}", source_system=255,
                                                         source_component=191))  # fmt: skip
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            for c in self.conns:
                c.mav.heartbeat_send(6, 8, 0, 0, 0)
                while c.recv_match(blocking=False) is not None:
                    pass
            self.stop.wait(0.5)

    def close(self) -> None:
        self.stop.set()
        self.th.join(2)
        for c in self.conns:
            c.close()


def test_orbit_and_rtl_on_test_started_sitl(pair, tmp_path) -> None:
    urls, _, _ = pair
    gcs = GcsHeartbeats(urls)
    try:
        _orbit_and_rtl(urls, tmp_path)
    finally:
        gcs.close()


def _orbit_and_rtl(urls: list[str], tmp_path: Path) -> None:
    _take_off_both(urls, tmp_path)
    r = _lfscan("orbit", "--cw", "--leader", urls[0], "--follower", urls[1], "--yes", "--out", tmp_path / "orbit",
                "--json", cwd=tmp_path, timeout_s=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    o = json.loads(r.stdout)
    turned = (o["bearing_to_deg"] - o["bearing_from_deg"]) % 360.0
    assert abs(turned - 45.0) < 12.0, o
    r = _lfscan("rtl", "--leader", urls[0], "--follower", urls[1], "--yes", "--wait-landed-s", "90",
                "--out", tmp_path / "rtl", "--json", cwd=tmp_path, timeout_s=150)  # fmt: skip
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["ok"] and all(res[k]["rtl_confirmed"] and res[k]["landed"] for k in ("leader", "follower")), (
        res
    )


def test_sigkill_mid_flight_both_land_at_launch_on_their_own(pair, tmp_path) -> None:
    """SIGKILL: nobody returns the vehicles; their GCS failsafe (FS_GCS_ENABLE 1) does, at launch."""
    from pymavlink import mavutil

    from lfscan_cli.flight.report import run_status

    urls, _, _ = pair
    run = tmp_path / "killed"
    p = subprocess.Popen(
        [sys.executable, "-m", "lfscan_cli", "fly", "--leader", urls[0], "--follower", urls[1], "--yes",
         "--max-steps", "30", "--out", str(run), "--json"],
        cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and p.poll() is None:
            ev = run / "events.jsonl"
            if ev.exists() and sum(e["kind"] == "step" for e in read_events(ev)) >= 2:
                break
            time.sleep(0.5)
        assert p.poll() is None, p.stderr.read()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    t_kill = time.time()
    assert run_status(run) == "killed"
    homes = {}
    ev = read_events(run / "events.jsonl")
    for sysid, url in enumerate(urls, start=1):
        c = mavutil.mavlink_connection("tcp:" + url.split("://")[1], source_system=254, source_component=1)
        try:
            c.mav.request_data_stream_send(sysid, 0, 0, 4, 1)
            home = c.recv_match(type="HOME_POSITION", blocking=True, timeout=5)
            if home is None:
                c.mav.command_long_send(sysid, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)
                home = c.recv_match(type="HOME_POSITION", blocking=True, timeout=5)
            homes[sysid] = home
            end = time.monotonic() + 150
            landed = False
            modes = set()
            while time.monotonic() < end:
                m = c.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True, timeout=2)
                if m is None:
                    continue
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    modes.add(m.custom_mode)
                    if not m.base_mode & 0x80 and modes & {6, 9}:
                        landed = True
                        break
            assert landed, f"vehicle {sysid} did not land and disarm by itself (modes seen {modes})"
            pos = c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
            import pymap3d

            n, e, _ = pymap3d.geodetic2ned(
                pos.lat * 1e-7, pos.lon * 1e-7, 0, home.latitude * 1e-7, home.longitude * 1e-7, 0
            )
            dist = math.hypot(n, e)
            print(
                f"vehicle {sysid}: landed {time.time() - t_kill:.0f} s after the kill, {dist:.2f} m from launch"
            )
            assert dist < 2.0
        finally:
            c.close()
    assert any(e["kind"] == "step" for e in ev)
    # The killed run is still analysable.
    r = _lfscan("latency", run, "--json", cwd=tmp_path, timeout_s=120)
    assert r.returncode in (0, 1) and "internal error" not in r.stderr, r.stderr


def test_fly_sitl_binary_plume_policy_mirror(pair) -> None:
    """lfscan starts both SITL instances itself (free instance numbers), waits for GPS/EKF/pre-arm and
    flies policies/plume (gas features live from --gas) in mirror mode (started in the background by the
    `pair` fixture)."""
    _, _, (bg, run, t0) = pair
    out, err = bg.communicate(timeout=400)
    r = subprocess.CompletedProcess(bg.args, bg.returncode, out, err)
    s = _check_flight(run, r, 3, "mirror")
    assert s["sitl"] == "arducopter" and len(set(s["sitl_instances"])) == 2
    waits = [e for e in read_events(run / "events.jsonl") if e["kind"] == "waiting"]
    assert any("GPS" in e["what"] or "EKF" in e["what"] or "pre-arm" in e["what"] for e in waits), waits
    # --gas on the real autopilot: beams.csv written as it flew, from ArduPilot's own positions.
    from lfscan_cli.gas.beamsfile import read_beams

    beams = read_beams(run)
    g = s["gas"]
    assert g["beams"] == len(beams) > 0 and g["error"] is None, g
    ev = read_events(run / "events.jsonl")
    # During flight only: from arming to the disarm after landing (none on the ground before or after).
    t_start = min(e["t_unix_s"] for e in ev if e["kind"] == "armed")
    t_end = max(e["t_unix_s"] for e in ev if e["kind"] == "landed") + 1.0
    assert (
        t_start <= beams.t_unix_s[0] and beams.t_unix_s[-1] <= t_end and np.all(np.diff(beams.t_unix_s) > 0)
    )
    world = _policy_world()[0]  # the world `fly` generated (seed 0 of the policy's world config)
    extent = np.array(world.shape) * world.voxel_m
    for p in beams.local_m(world):  # both ends inside the mission volume
        assert np.all(p >= 0) and np.all(p <= extent), (p.min(axis=0), p.max(axis=0))
    assert np.all(beams.ppm_m >= 0)
    # The site's simulated station wrote its record beside them, once a second, covering every beam.
    from lfscan_cli.gas.windfile import read_wind

    wind = read_wind(run)
    assert g["wind_readings"] == len(wind) and wind.t_unix_s[0] <= beams.t_unix_s[0]
    assert np.all(np.diff(wind.t_unix_s) > 0.5)
    wind.check_spans(beams.t_unix_s)
    # policies/plume flew on live gas features from these beams: every decision's, recomputed.
    from lfscan_cli.gas.config import load_gas_config
    from lfscan_cli.gas.live import replay_features
    from lfscan_cli.rl.policy import load_policy

    dec = [e for e in ev if e["kind"] == "gas_features"]
    assert 3 <= len(dec) <= 4 and all(e["new_beams"] > 0 for e in dec), dec
    got = np.array([e["features"] for e in dec])
    want = replay_features(
        beams,
        world,
        load_policy(PLUME_POLICY).env_config,
        load_gas_config(GAS_TOML).wind,
        [e["beams_read"] for e in dec],
        leader_vox=[e["leader_vox"] for e in dec],
        follower_vox=[e["follower_vox"] for e in dec],
        sensor=load_gas_config(GAS_TOML).sensor,
    )
    np.testing.assert_allclose(got, want, atol=1e-6)
    floor = [e for e in ev if e["kind"] == "sitl_floor"]
    assert len(floor) == 1 and floor[0]["min_up_m"] > max(floor[0]["ground_up_m"])
    assert floor[0]["floor_vox"] * world.voxel_m >= max(floor[0]["ground_up_m"])
    cmd = (run / "sitl" / "instance0" / "command.txt").read_text()
    assert (
        "--model x" in cmd and "SYSID_THISMAV" not in (run / "sitl" / "instance0" / "lfscan.parm").read_text()
    )
    print(f"fly --sitl --sitl-binary mirror: {time.monotonic() - t0:.0f} s, lag {s['follower_lag_s']}, "
          f"mission {s['mission_s']:.1f} s")  # fmt: skip
