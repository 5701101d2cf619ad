"""Imported worlds work where generated ones do: eval, the safety shield, fly (embedded simulator), plot, export."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.sites import Box, ImportConfig, import_site
from lfscan_cli.world.grid import save_world
from tests.conftest import NO_ARDUCOPTER, arducopter_binary
from tests.flight.conftest import free_udp_pair
from tests.sites.conftest import geodata


@pytest.fixture(scope="module")
def mn_world(tmp_path_factory):
    """36 x 48 m of the Minnesota DEM at 3 m voxels (12 x 16 columns), 15 m of airspace."""
    dem = geodata("opengeos-lidar_dem.tif")
    w = import_site(
        Box.from_center(46.50604, -93.91951, 36.0, 48.0), ImportConfig(voxel_m=3.0, top_m=15.0), dem=dem
    ).world
    p = tmp_path_factory.mktemp("w") / "mn.npz"
    save_world(w, p)
    return w, p


@pytest.fixture(scope="module")
def nebraska_world():
    """The Nebraska LiDAR tile (ground, vegetation, a building) at 1 m voxels."""
    path = geodata("laspy_file_with_both_wkt_and_geotiff_vlrs.las")
    return import_site(
        Box.from_center(41.454855, -97.062595, 10.0, 16.0),
        ImportConfig(voxel_m=1.0, fill_m=5.0, top_m=8.0),
        points=[path],
    ).world


def test_eval_baseline_on_an_imported_world(run_cli, mn_world) -> None:
    _, p = mn_world
    r = run_cli("eval", "--baseline", "lawnmower", "--episodes", "2", "--world", str(p), "--json")
    assert r.code == 0, r.err
    assert 0 < r.json()["coverage_mean"] <= 1


@pytest.mark.slow
def test_eval_shipped_policy_on_an_imported_world(run_cli, mn_world) -> None:
    _, p = mn_world
    r = run_cli("eval", "policies/default", "--episodes", "2", "--world", str(p), "--json")
    assert r.code == 0, r.err
    assert 0 < r.json()["coverage_mean"] <= 1


def test_shield_refuses_terrain_buildings_and_outside(nebraska_world) -> None:
    from lfscan_cli.errors import SafetyError
    from lfscan_cli.flight.safety import Shield

    w = nebraska_world
    sh = Shield(w)
    top = w.ground_top_vox()
    i, j = np.unravel_index(np.argmax(top), top.shape)  # the roof column
    v = w.voxel_m
    below_roof = ((i + 0.5) * v, (j + 0.5) * v, -(top[i, j] - 0.5) * v)
    above_roof = ((i + 0.5) * v, (j + 0.5) * v, -(top[i, j] + 1.5) * v)
    assert top[i, j] * v > 3  # the building stands above the ground around it
    with pytest.raises(SafetyError, match="occupied"):
        sh.check(1, below_roof, None)
    assert sh.check(1, above_roof, None).alt_m > w.origin_lla[2]
    k, m = np.unravel_index(np.argmin(top), top.shape)
    low = ((k + 0.5) * v, (m + 0.5) * v, -(top[k, m] + 0.5) * v)
    if top[i, j] > top[k, m] + 1:
        # Flying low from the lowest column straight through the roof column is refused.
        through = ((2 * i - k + 0.5) * v, (2 * j - m + 0.5) * v, low[2])
        with pytest.raises(SafetyError):
            sh.check(1, through, low)
    with pytest.raises(SafetyError, match="outside"):
        sh.check(1, (-5.0, 1.0, -5.0), None)


@pytest.mark.slow
def test_fly_on_imported_world_then_plot_and_export(run_cli, mn_world, tmp_path) -> None:
    """A 3-step greedy mission on the real terrain (embedded simulator, fast vehicles): ~30 s."""
    import laspy

    _, p = mn_world
    cfg = tmp_path / "fly.toml"
    cfg.write_text(
        "[flight]\nmax_steps = 3\nstep_timeout_s = 20.0\nland_timeout_s = 90.0\n"
        "[env]\nwindow_vox = 5\nspacing_vox = 2\ncoarse_blocks = [2, 2, 2]\n"
        f"[sim]\nudp_port_base = {free_udp_pair()}\nspeed_m_s = 8.0\nspeed_up_m_s = 6.0\nspeed_down_m_s = 6.0\n"
        "accel_m_s2 = 6.0\naccel_z_m_s2 = 6.0\nland_speed_m_s = 3.0\nland_alt_low_m = 2.0\nrtl_loiter_s = 0.0\n"
        "land_disarm_s = 0.3\ngps_warmup_s = 0.5\nwind_gust_m_s = 0.05\n"
    )
    out = tmp_path / "run"
    r = run_cli(
        "fly",
        "--sitl",
        "--baseline",
        "greedy",
        "--world",
        str(p),
        "--config",
        str(cfg),
        "--out",
        str(out),
        "--json",
    )
    assert r.code == 0, r.err
    s = r.json()
    assert s["landed"] is True and s["steps"] == 3
    assert s["targets_audit"]["outside_volume"] == 0 and s["targets_audit"]["in_occupied"] == 0
    assert s["coverage"] > 0
    assert run_cli("plot", "trajectory", str(out)).code == 0
    r = run_cli("export", str(out), "--json")
    assert r.code == 0, r.err
    with np.load(out / "coverage.npz") as z:
        measured = int(z["measured"].sum())
        n_track = len(z["leader_lla"])
    las = laspy.read(out / "export" / "voxels.las")
    assert int((np.asarray(las.classification) == 64).sum()) == measured > 0
    import geopandas as gpd

    g = gpd.read_file(out / "export" / "tracks.geojson")
    lead = g[g["name"] == "leader track"].geometry.iloc[0]
    assert len(lead.coords) == n_track


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.skipif(arducopter_binary() is None, reason=NO_ARDUCOPTER)
def test_fly_imported_world_on_arducopter_sitl(run_cli, tmp_path) -> None:
    """Real ArduPilot SITL over the imported Minnesota DEM: homes on the terrain of the launch columns."""
    import json

    import pymap3d

    dem = geodata("opengeos-lidar_dem.tif")
    w = import_site(
        Box.from_center(46.50604, -93.91951, 300.0, 300.0), ImportConfig(voxel_m=4.0, top_m=40.0), dem=dem
    ).world
    p = tmp_path / "mn.npz"
    save_world(w, p)
    out = tmp_path / "run"
    r = run_cli("fly", "--sitl", "--sitl-binary", str(arducopter_binary()), "--baseline", "greedy", "--world", str(p),
                "--max-steps", "3", "--out", str(out), "--json")  # fmt: skip
    assert r.code == 0, r.err
    s = r.json()
    assert s["landed"] and s["steps"] == 3
    assert s["targets_audit"]["outside_volume"] == 0 and s["targets_audit"]["in_occupied"] == 0
    # The leader's --home is its launch column's centre at the imported terrain's altitude.
    cmd = (out / "sitl" / "instance0" / "command.txt").read_text()
    lat, lon, alt = (float(x) for x in cmd.split("--home ")[1].split()[0].split(",")[:3])
    n, e, d = pymap3d.geodetic2ned(lat, lon, alt, *w.origin_lla)
    i, j = int(n // w.voxel_m), int(e // w.voxel_m)
    assert abs(-d - w.ground_top_vox()[i, j] * w.voxel_m) < 0.05
    assert json.loads((out / "summary.json").read_text())["launch_vox"][:2] == [i, j]
