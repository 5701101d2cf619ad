"""A gas-observing policy in flight: `lfscan fly --sitl --policy policies/plume --gas PLUME.toml`.

One real flight on the embedded simulator (real MAVSDK links, the shipped world and plume of the
README's gas example, ~35 s): it exits 0, both land at launch, beams.csv is written, and the gas
features the policy saw at each decision (events.jsonl `gas_features`) are recomputed from beams.csv
by a slow per-beam reference written here (pymap3d, the feature formulas of the env's docstring, the
noise gate and the step's beam of gas/live.py's).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.flight.runlog import read_events
from lfscan_cli.gas.beamsfile import read_beams

REPO = Path(__file__).resolve().parents[2]
PLUME_POLICY = REPO / "policies" / "plume"
PLUME_FLY = REPO / "examples" / "gas" / "plume_fly.toml"
WORLD = REPO / "examples" / "world.npz"

FAST = """
[flight]
step_timeout_s = 20.0
land_timeout_s = 90.0

[sim]
udp_port_base = {port}
speed_m_s = 8.0
speed_up_m_s = 6.0
speed_down_m_s = 6.0
accel_m_s2 = 6.0
accel_z_m_s2 = 6.0
land_speed_m_s = 3.0
land_alt_low_m = 2.0
rtl_loiter_s = 0.0
land_disarm_s = 0.3
gps_warmup_s = 0.5
wind_gust_m_s = 0.05
"""


def reference_features(
    rows, world, decisions, voxels, background_ppm, from_deg, speed_mps, sensor, blocks=(4, 4)
):
    """The features of each decision, beam by beam (the env's definitions, written out again): a beam
    counts above 4 sd of the sensor's noise; "last" is the mean of the step's beams with the pair in
    the decision's voxels (`voxels`: (leader, follower) per decision), else the step's newest; the
    beams before the first decision (take-off) are not in them."""
    import pymap3d

    lat0, lon0, alt0 = world.origin_lla
    x, y, _ = world.shape
    en, ee = -(-x // blocks[0]), -(-y // blocks[1])

    def feat(v: float) -> float:
        return min(math.log1p(max(v, 0.0) / 5.0) / 6.0, 1.0)

    def gate(excess: float, reading: float, n: int) -> float:
        sd = math.hypot(sensor.noise_ppm_m, sensor.noise_rel * reading) / math.sqrt(n)
        return excess if excess > 4.0 * sd else 0.0

    def block(n_m: float, e_m: float) -> int:
        k = min(max(int(n_m // world.voxel_m), 0), x - 1) // en * blocks[1]
        return k + min(max(int(e_m // world.voxel_m), 0), y - 1) // ee

    best, bmax = 0.0, [0.0] * (blocks[0] * blocks[1])
    out, done = [], decisions[0]  # the take-off's beams (read at the first decision) are not shown
    for n, (lv, fv) in zip(decisions, voxels, strict=True):
        step = []
        for i in range(done, n):
            t, la, lo, al, fla, flo, fal, ppm_m = rows[i]
            a = pymap3d.geodetic2ned(la, lo, al, lat0, lon0, alt0)
            b = pymap3d.geodetic2ned(fla, flo, fal, lat0, lon0, alt0)
            excess = ppm_m - background_ppm * math.dist(a, b)
            k = block(a[0], a[1])
            bmax[k] = max(bmax[k], gate(excess, ppm_m, 1))
            best = max(best, gate(excess, ppm_m, 1))
            vox_a = [int(a[0] // world.voxel_m), int(a[1] // world.voxel_m), int(-a[2] // world.voxel_m)]
            vox_b = [int(b[0] // world.voxel_m), int(b[1] // world.voxel_m), int(-b[2] // world.voxel_m)]
            step.append((excess, ppm_m, k, vox_a == list(lv) and vox_b == list(fv)))
        done = n
        last = 0.0
        if step:
            here = [s for s in step if s[3]] or step[-1:]
            last = gate(sum(s[0] for s in here) / len(here), sum(s[1] for s in here) / len(here), len(here))
            bmax[here[-1][2]] = max(bmax[here[-1][2]], last)
            best = max(best, last)
        wn, we = -math.cos(math.radians(from_deg)), -math.sin(math.radians(from_deg))
        out.append([wn, we, min(speed_mps / 10.0, 1.0), feat(last), feat(best), *(feat(v) for v in bmax)])
    return np.array(out)


@pytest.mark.slow
def test_plume_policy_flies_on_live_gas_features(run_cli, tmp_path) -> None:
    from lfscan_cli.world import load_world
    from tests.flight.conftest import free_udp_pair

    cfg = tmp_path / "fast.toml"
    cfg.write_text(FAST.format(port=free_udp_pair()))
    run = tmp_path / "run"
    r = run_cli(
        "fly", "--sitl", "--policy", PLUME_POLICY, "--gas", PLUME_FLY, "--world", WORLD, "--config", cfg,
        "--max-steps", "4", "--out", run, "--json",
    )  # fmt: skip
    assert r.code == 0, r.err
    s = json.loads(r.out)
    assert s["landed"] and s["steps"] >= 1
    for role in ("leader", "follower"):
        assert s["vehicles"][role]["distance_from_launch_m"] < 1.5, s["vehicles"]
    g = s["gas"]
    assert g["live_features"]["features"] == 21 and g["live_features"]["carried_beams_in_map"] == 0
    beams = read_beams(run)
    assert len(beams) == g["beams"] > 0
    decisions = [e for e in read_events(run / "events.jsonl") if e["kind"] == "gas_features"]
    assert s["steps"] <= len(decisions) <= s["steps"] + 1  # each step, and a last decision to return
    counts = [int(e["beams_read"]) for e in decisions]
    assert counts == sorted(counts) and counts[-1] <= len(beams) and counts[0] > 0  # take-off beams
    assert decisions[0]["take_off_beams"] == counts[0] and decisions[0]["features"][3:5] == [0.0, 0.0]
    seen = np.array([e["features"] for e in decisions])
    rows = np.loadtxt(run / "beams.csv", delimiter=",", skiprows=1, ndmin=2)
    from lfscan_cli.gas.config import load_gas_config

    voxels = [(e["leader_vox"], e["follower_vox"]) for e in decisions]
    sensor = load_gas_config(PLUME_FLY).sensor
    ref = reference_features(rows, load_world(WORLD), counts, voxels, 1.9, 180.0, 4.0, sensor)
    np.testing.assert_allclose(seen, ref, atol=2e-6)
    assert all(e["step_beams"] >= 1 for e in decisions[1:])  # the step's beam: where the pair hovered
    np.testing.assert_allclose(
        seen[:, 0:3], np.tile([1.0, 0.0, 0.4], (len(seen), 1)), atol=1e-7
    )  # wind from the south, 4 m/s
    # The features moved with the beams: new beams at every decision, the map holds the sortie's largest.
    assert all(int(e["new_beams"]) > 0 for e in decisions)
    assert seen[-1, 4] == pytest.approx(seen[-1, 5:].max(), abs=1e-7)


@pytest.mark.slow
def test_plume_survey_flies_crosswind_of_the_flights_wind(run_cli, tmp_path) -> None:
    """`fly --baseline plume-survey --gas`: the baseline gets the --gas wind (here from the west, not the
    example's south) and turns the formation across it before its transects."""
    from tests.flight.conftest import free_udp_pair

    cfg = tmp_path / "fast.toml"
    cfg.write_text(FAST.format(port=free_udp_pair()))
    plume = tmp_path / "west.toml"
    plume.write_text(PLUME_FLY.read_text().replace("from_deg = 180.0", "from_deg = 270.0"))
    run = tmp_path / "run"
    r = run_cli(
        "fly", "--sitl", "--baseline", "plume-survey", "--gas", plume, "--world", WORLD, "--config", cfg,
        "--max-steps", "4", "--out", run, "--json",
    )  # fmt: skip
    assert r.code == 0, r.err
    s = json.loads(r.out)
    assert s["landed"] and s["policy"] == "baseline:plume-survey" and s["gas"]["beams"] > 0
    steps = [e for e in read_events(run / "events.jsonl") if e["kind"] == "step"]
    # Wind from the west blows east: crosswind is north-south, bearing 4 (south) or 0 (north).
    assert steps and steps[-1]["bearing_idx"] in (0, 4), [(e["action"], e["bearing_idx"]) for e in steps]
    # It observes the live gas features (the wind, and the last beam's excess for its layer stacking).
    dec = [e for e in read_events(run / "events.jsonl") if e["kind"] == "gas_features"]
    assert len(steps) <= len(dec) <= len(steps) + 1 and s["gas"]["live_features"]["features"] > 5
    np.testing.assert_allclose([e["features"][:3] for e in dec], [[0.0, 1.0, 0.4]] * len(dec), atol=1e-7)


@pytest.mark.slow
def test_a_beams_file_damaged_in_flight_ends_in_return_to_launch(run_cli, tmp_path) -> None:
    """A way out of a gas flight (~30 s): the live features cannot read beams.csv any more (a row that
    is not 8 numbers appended after the first step): one-line error, exit 1, both vehicles back at
    launch and landed, and the logs as they were written (events, summary with the gas record)."""
    import threading
    import time

    from tests.flight.conftest import free_udp_pair

    cfg = tmp_path / "fast.toml"
    cfg.write_text(FAST.format(port=free_udp_pair()))
    run = tmp_path / "run"
    done = threading.Event()

    def damage() -> None:
        ev = run / "events.jsonl"
        while not done.is_set():
            if ev.exists() and any(e["kind"] == "step" for e in read_events(ev)):
                with (run / "beams.csv").open("a") as fh:
                    fh.write("not,a,beam\n")
                return
            time.sleep(0.2)

    t = threading.Thread(target=damage, daemon=True)
    t.start()
    try:
        r = run_cli(
            "fly", "--sitl", "--policy", PLUME_POLICY, "--gas", PLUME_FLY, "--world", WORLD, "--config", cfg,
            "--max-steps", "6", "--out", run, "--json",
        )  # fmt: skip
    finally:
        done.set()
        t.join(timeout=5)
    assert r.code == 1, r.err
    s = json.loads(r.out)
    assert s["end_reason"] == "error" and "not 8 numbers" in s["message"] and 1 <= s["steps"] < 6
    assert s["landed"] and all(v["distance_from_launch_m"] < 1.5 for v in s["vehicles"].values())
    assert all(v["mode"] == "RTL" for v in s["vehicles"].values())
    assert s["gas"]["beams"] > 0 and s["gas"]["plume_digest"] and s["gas"]["plume_config"]["sources"]
    ev = read_events(run / "events.jsonl")
    assert [e["kind"] for e in ev].count("landed") == 2 and any(e["kind"] == "mission_end" for e in ev)
    assert json.loads((run / "summary.json").read_text())["end_reason"] == "error"
    assert "\n" not in s["message"]
