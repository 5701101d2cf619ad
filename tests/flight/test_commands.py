"""`lfscan orbit` and `lfscan rtl` against the embedded simulator with both copters hovering."""

from __future__ import annotations

import math

import pytest

from lfscan_cli.flight.link import LinkHub
from lfscan_cli.flight.runlog import TlogWriter
from lfscan_cli.sim.config import SimConfig
from lfscan_cli.sim.simulator import Simulator
from tests.flight.conftest import FAST_SIM, free_udp_pair

pytestmark = pytest.mark.slow


@pytest.fixture
def hovering(tmp_path):
    """Two simulated copters (follower 6 m east of the leader) hovering at 6 m in GUIDED."""
    cfg = SimConfig(
        logs_dir=None, udp_port_base=free_udp_pair(), offsets_m=((0.0, 0.0), (0.0, 6.0)), **FAST_SIM
    )
    with Simulator(cfg) as sim:
        urls = sim.connection_urls()
        tlog = TlogWriter(tmp_path / "setup.tlog")
        hub = LinkHub(tlog)
        try:
            links = [hub.connect(u, name=f"v{k}", sysid=k, timeout_s=10) for k, u in enumerate(urls, start=1)]
            for link in links:
                link.request_streams()
                link.wait_until(lambda s: s.gps_fix_type >= 3 and s.has_home, 10, "gps")
                link.set_mode("GUIDED")
            for link in links:
                link.wait_until(lambda s: True, 1, "")
                for _ in range(20):
                    try:
                        link.arm()
                        break
                    except Exception:  # noqa: BLE001 - pre-arm checks clear after the GPS warm-up
                        link.wait_update(0.3)
                link.takeoff(6.0)
            for link in links:
                link.wait_until(lambda s: s.rel_alt_m > 5.7 and abs(s.vd_m_s) < 0.3, 20, "takeoff")
        finally:
            hub.close()
            tlog.close()
        yield sim, urls


def _bearing_deg(sim) -> float:
    a, b = sim.vehicle(1), sim.vehicle(2)
    return math.degrees(math.atan2(b.east_m - a.east_m, b.north_m - a.north_m)) % 360.0


def test_orbit_then_rtl(run_cli, hovering, tmp_path) -> None:
    sim, urls = hovering
    assert abs(_bearing_deg(sim) - 90.0) < 10.0
    lead0 = sim.vehicle(1)
    r = run_cli("orbit", "--cw", "--steps", "2", "--leader", urls[0], "--follower", urls[1], "--yes",
                "--out", tmp_path / "orbit", "--json")  # fmt: skip
    assert r.code == 0, r.err
    res = r.json()
    assert res["steps"] == 2 and abs(res["radius_m"] - 6.0) < 1.0
    # Clockwise seen from above: east (90) -> south-east -> south (180); the leader did not move.
    assert abs(_bearing_deg(sim) - 180.0) < 12.0, _bearing_deg(sim)
    lead1 = sim.vehicle(1)
    assert math.hypot(lead1.north_m - lead0.north_m, lead1.east_m - lead0.east_m) < 1.0
    dist = math.hypot(sim.vehicle(2).north_m - lead1.north_m, sim.vehicle(2).east_m - lead1.east_m)
    assert abs(dist - 6.0) < 1.0
    r = run_cli(
        "orbit", "--ccw", "--leader", urls[0], "--follower", urls[1], "--yes", "--out", tmp_path / "orbit2"
    )
    assert r.code == 0, r.err
    assert abs(_bearing_deg(sim) - 135.0) < 12.0

    # With a world: an obstacle on the clockwise arc (between the follower at 135 deg and 180 deg)
    # refuses the whole step before anything is sent; the follower stays where it is.
    import numpy as np
    import pymap3d

    from lfscan_cli.world import World, save_world

    lat, lon, alt = sim.home_lla(1)
    olat, olon, oalt = pymap3d.ned2geodetic(-20.0, -20.0, 0.0, lat, lon, alt)  # leader at N 20, E 20
    occ = np.zeros((20, 20, 10), dtype=bool)
    occ[:, :, 0] = True
    occ[6:8, 10:12, 1:5] = True  # N 12..16 m, E 20..24 m: on the arc from 135 to 180 deg at 6 m radius
    wpath = tmp_path / "w.npz"
    save_world(World(occupied=occ, voxel_m=2.0, origin_lla=(olat, olon, oalt)), wpath)
    b0 = _bearing_deg(sim)
    r = run_cli(
        "orbit",
        "--cw",
        "--leader",
        urls[0],
        "--follower",
        urls[1],
        "--world",
        wpath,
        "--yes",
        "--out",
        tmp_path / "o3",
    )
    assert r.code == 1 and "occupied" in r.err, r.err
    assert abs(_bearing_deg(sim) - b0) < 5.0
    r = run_cli(
        "orbit",
        "--ccw",
        "--leader",
        urls[0],
        "--follower",
        urls[1],
        "--world",
        wpath,
        "--yes",
        "--out",
        tmp_path / "o4",
    )
    assert r.code == 0, r.err
    assert abs(_bearing_deg(sim) - 90.0) < 12.0

    r = run_cli(
        "rtl",
        "--leader",
        urls[0],
        "--follower",
        urls[1],
        "--wait-landed-s",
        "60",
        "--out",
        tmp_path / "rtl",
        "--json",
    )
    assert r.code == 0, r.err
    res = r.json()
    assert res["ok"] and res["leader"]["rtl_confirmed"] and res["follower"]["rtl_confirmed"]
    for k in (1, 2):
        tr = sim.vehicle(k)
        assert tr.landed and not tr.armed
        assert math.hypot(tr.north_m - tr.home_north_m, tr.east_m - tr.home_east_m) < 2.0


def test_orbit_refuses_vehicles_on_the_ground_and_rtl_names_the_missing_one(run_cli, tmp_path) -> None:
    cfg = SimConfig(logs_dir=None, udp_port_base=free_udp_pair(), **FAST_SIM)
    with Simulator(cfg) as sim:
        urls = sim.connection_urls()
        r = run_cli(
            "orbit", "--cw", "--leader", urls[0], "--follower", urls[1], "--yes", "--out", tmp_path / "o"
        )
        assert r.code == 1 and "must be flying in GUIDED" in r.err
        nobody = f"udpin://127.0.0.1:{free_udp_pair()}"
        r = run_cli(
            "rtl",
            "--leader",
            urls[0],
            "--follower",
            nobody,
            "--connect-timeout-s",
            "2",
            "--out",
            tmp_path / "r",
        )
        assert r.code == 1 and "follower" in r.err and len(r.err.strip().splitlines()) == 1


def test_fly_refuses_a_world_far_from_the_vehicles_and_asks_for_confirmation(run_cli, tmp_path) -> None:
    # Vehicles at ArduPilot's CMAC home (Australia); the generated world's origin is in Zurich.
    cfg = SimConfig(logs_dir=None, udp_port_base=free_udp_pair(), **FAST_SIM)
    with Simulator(cfg) as sim:
        urls = sim.connection_urls()
        args = ("fly", "--leader", urls[0], "--follower", urls[1], "--baseline", "greedy")
        r = run_cli(*args, "--out", tmp_path / "a")
        assert r.code == 1 and "pass --yes" in r.err and not (tmp_path / "a").exists()
        r = run_cli(*args, "--yes", "--out", tmp_path / "b", "--json")
        assert r.code == 1 and "outside the world" in r.err, r.err
        assert r.json()["end_reason"] == "error" and r.json()["steps"] == 0
        for k in (1, 2):
            assert not sim.vehicle(k).armed and sim.vehicle(k).landed


def test_fly_running_vehicles_with_a_world_around_them(run_cli, small_toml, tmp_path) -> None:
    """`lfscan fly --leader --follower`: start over the leader's home, follower into formation, home again."""
    import numpy as np
    import pymap3d

    from lfscan_cli.world import World, save_world

    # Vehicles with their GCS failsafe on (FS_GCS_ENABLE 1): lfscan refuses real vehicles without one.
    cfg = SimConfig(logs_dir=None, udp_port_base=free_udp_pair(), fs_gcs_enable=1, **FAST_SIM)
    with Simulator(cfg) as sim:
        lat, lon, alt = sim.home_lla(1)
        olat, olon, _ = pymap3d.ned2geodetic(-24.0, -24.0, 0.0, lat, lon, alt)
        occ = np.zeros((16, 16, 8), dtype=bool)
        occ[:, :, 0] = True  # the ground layer: its top is the simulator's flat ground at home
        occ[4, 4, 1:3] = True
        wpath = tmp_path / "site.npz"
        save_world(World(occupied=occ, voxel_m=3.0, origin_lla=(olat, olon, alt - 3.0)), wpath)
        urls = sim.connection_urls()
        r = run_cli("fly", "--leader", urls[0], "--follower", urls[1], "--world", wpath, "--baseline", "greedy",
                    "--config", small_toml(steps=2), "--yes", "--out", tmp_path / "run", "--json")  # fmt: skip
        assert r.code == 0, r.err
        s = r.json()
        assert s["landed"] and s["steps"] == 2 and s["targets_audit"]["outside_volume"] == 0
        assert s["leader"]["sysid"] == 1 and s["follower"]["sysid"] == 2
        for k in (1, 2):
            tr = sim.vehicle(k)
            assert tr.landed and not tr.armed
            assert math.hypot(tr.north_m - tr.home_north_m, tr.east_m - tr.home_east_m) < 2.0
