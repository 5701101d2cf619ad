"""The plume-survey policy: a safe plan, crosswind transects, home in time, beams through a real plume."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lfscan_cli.env import BatchedScanEnv, EnvConfig
from lfscan_cli.env.actions import RETURN
from lfscan_cli.errors import ConfigError
from lfscan_cli.gas.config import GasConfig, SourceConfig, WindConfig
from lfscan_cli.gas.plume import wind_to_unit
from lfscan_cli.rl.baselines import make_baseline
from lfscan_cli.rl.plume_survey import PlumeSurveyPolicy
from lfscan_cli.world import WorldConfig, generate_world
from lfscan_cli.world.geometry import formation_offsets_table

WORLD = WorldConfig(
    size_n_vox=32,
    size_e_vox=32,
    size_u_vox=16,
    voxel_m=4.0,
    hill_height_vox=5.0,
    hill_scale_vox=12.0,
    tree_density=0.02,
    building_density=0.004,
)


def gas_config(from_deg: float, *, north_m: float = 64.0, east_m: float = 64.0, rate_g_s: float = 1.0):
    wind = WindConfig(speed_mps=4.0, from_deg=from_deg, stability="D")
    return GasConfig(sources=(SourceConfig(north_m=north_m, east_m=east_m, rate_g_s=rate_g_s),), wind=wind)


def env_config(from_deg: float, **kw) -> EnvConfig:
    return EnvConfig(world=WORLD, procedural=False, max_steps=400, gas=gas_config(from_deg, **kw))


@pytest.fixture(scope="module")
def world():
    return generate_world(WORLD, 1_000_000_007)


def test_needs_the_wind():
    with pytest.raises(ConfigError, match="needs the wind"):
        make_baseline("plume-survey", EnvConfig(world=WORLD))
    assert isinstance(make_baseline("plume-survey", env_config(270.0)), PlumeSurveyPolicy)


@pytest.mark.parametrize("from_deg", [0.0, 37.0, 90.0, 135.0, 200.0, 290.0])
def test_plan_is_inside_free_and_crosswind(world, from_deg):
    cfg = env_config(from_deg)
    pol = PlumeSurveyPolicy(cfg)
    down = np.array(wind_to_unit(from_deg))
    b, legs = pol.plan_legs(world.occupied, down)
    assert len(legs) >= 4
    off = formation_offsets_table(cfg.spacing_vox)[b]
    # The follower points crosswind (within the 22.5 deg of the 8 bearings).
    along = (off[0] * down[0] + off[1] * down[1]) / np.hypot(off[0], off[1])
    assert abs(along) <= math.sin(math.radians(22.5)) + 1e-9
    shape = np.array(world.shape)
    ground = world.ground_top_vox()
    for leg in legs:
        fol = leg + off
        for v in (leg, fol):
            assert (v >= 0).all() and (v < shape).all()
            assert not world.occupied[v[:, 0], v[:, 1], v[:, 2]].any()
        assert (leg[:, 2] >= ground[leg[:, 0], leg[:, 1]]).all()  # above terrain (and trees)
        # The line runs crosswind: its end-to-end direction is perpendicular to the wind.
        span = (leg[-1, :2] - leg[0, :2]).astype(float)
        assert np.hypot(*span) >= 8
        assert abs(span @ down) / np.hypot(*span) < 0.3
        # Horizontal steps are 4-connected (one axis at a time), as the pair moves.
        steps = np.abs(np.diff(leg[:, :2], axis=0)).sum(axis=1)
        assert (steps <= 1).mean() > 0.9
    # Lowest layers first: the layers flown never go down along the plan by more than the terrain makes.
    lows = [int(np.percentile(leg[:, 2], 25)) for leg in legs]
    assert lows[0] <= np.median(lows)


def fly(cfg: EnvConfig, world, sorties: int = 1, seed: int = 3, pol=None):
    """One pair, the sorties in sequence with the map carried over; (leader, follower) voxels, stats.
    The env carries the plume only when the config observes gas."""
    env_cfg = cfg if cfg.gas is not None and cfg.gas.observe else dataclasses.replace(cfg, gas=None)
    env = BatchedScanEnv(env_cfg, num_envs=1, seed=seed, world=world)
    obs = env.reset(seed=seed)
    st = env.state
    launch, bearing = st.leader_vox[0].copy(), int(st.bearing_idx[0])
    pol = PlumeSurveyPolicy(cfg) if pol is None else pol
    lead, fol, stats, legs = [], [], [], []
    for s in range(sorties):
        if s:
            env.step_idx[0] = 0
            obs = env.place(0, launch, bearing, home_vox=launch, battery_frac=np.ones(2))
        pol.reset(np.ones(1, dtype=bool))
        while True:
            a = pol.act(obs, st)
            if len(legs) == s:  # the plan of sortie s, made at its first step
                legs.append([leg.copy() for leg in pol.legs[0]])
            if a[0] == RETURN and s < sorties - 1:
                break
            obs, _, term, trunc = env.step(a)
            if term[0] or trunc[0]:
                stats.append(env.pop_episode_stats())
                break
            lead.append(st.leader_vox[0].copy())
            fol.append(st.follower_vox[0].copy())
    return np.array(lead), np.array(fol), stats, legs


def test_flies_home_in_time_without_collisions(world):
    lead, fol, stats, _ = fly(env_config(250.0), world)
    s = stats[0]
    assert s["returned_home"][0] and not s["depleted"][0]
    assert s["collisions"][0] == 0 and s["boundary_hits"][0] == 0
    assert len(lead) > 150  # it used the battery, not only the first minutes of it


def test_next_sortie_flies_the_next_legs(world):
    _, _, _, legs = fly(env_config(120.0), world, sorties=2)

    def ends(leg):
        return frozenset([tuple(leg[0]), tuple(leg[-1])])

    plan = [ends(leg) for leg in legs[0]]
    # Sortie 2 skips the legs sortie 1 measured: it starts several legs into the plan.
    assert len(legs[1]) < len(legs[0])
    assert plan.index(ends(legs[1][0])) >= 4


def plume_case(from_deg: float = 300.0, **kw) -> EnvConfig:
    """A weak release on the ground 40 m upwind of the world's centre, 10 m off the wind axis."""
    wn, we = wind_to_unit(from_deg)
    n = 64.0 - 40.0 * wn - 10.0 * we
    e = 64.0 - 40.0 * we + 10.0 * wn
    cfg = env_config(from_deg, north_m=n, east_m=e, rate_g_s=0.3)
    return dataclasses.replace(cfg, gas=dataclasses.replace(cfg.gas, **kw)) if kw else cfg


def beam_excess(cfg: EnvConfig, world, lead, fol) -> np.ndarray:
    from lfscan_cli.gas.beams import BeamSimulator
    from lfscan_cli.gas.plume import Plume

    vm = world.voxel_m
    sim = BeamSimulator(Plume(cfg.gas, world), world)
    a, b = (lead + 0.5) * vm, (fol + 0.5) * vm
    ok = sim.clear(a, b)
    return sim.true_ppm_m(None, a[ok], b[ok]) - cfg.gas.background_ppm * np.linalg.norm(a[ok] - b[ok], axis=1)


def test_beams_cross_a_real_plume(world):
    cfg = plume_case()
    lead, fol, _, _ = fly(cfg, world)
    excess = beam_excess(cfg, world, lead, fol)
    assert (excess > cfg.gas.sensor.floor_ppm_m).sum() >= 10 and excess.max() > 3 * cfg.gas.sensor.floor_ppm_m


def test_reading_the_plume_stacks_around_it(world):
    """With [gas] observe (the env carries the plume, the survey reads the gas features): the layers
    where the laser read the plume are noted, and the rest of the campaign flies the layers around
    them first on the configured planes, before the other layers, and the planes in between last.
    (Since session 5's nine planes, this reordering reads as many beams in the plume as the blind plan
    in these cases: it no longer adds crossings, it must not cost them either.)"""
    seeing = plume_case(observe=True)
    pol = PlumeSurveyPolicy(seeing)
    lead, fol, _, _ = fly(seeing, world, sorties=2, pol=pol)
    assert pol.found[0]
    lo, hi = min(pol.found[0]) - 1, max(pol.found[0]) + 1
    rank = [
        (mid, not lo <= u <= hi)
        for k, (u, mid) in enumerate(zip(pol.leg_layer[0], pol.leg_mid[0], strict=True))
        if k not in pol.repeat_legs[0]
    ]
    assert rank == sorted(rank) and not rank[0][1]  # the plan after the last replan
    blind = plume_case()
    floor = blind.gas.sensor.floor_ppm_m
    seen = (beam_excess(blind, world, lead, fol) > floor).sum()
    lead_b, fol_b, _, _ = fly(blind, world, sorties=2)
    assert seen >= (beam_excess(blind, world, lead_b, fol_b) > floor).sum() > 10


def test_plume_segments_are_flown_again(world):
    """With the laser read live, the part of a leg on which the plume read (padded) is flown again:
    `repeat_passes` right after the leg, `revisit_passes` at the start of each later sortie. Both put
    more beams through the plume in the same sorties; every repeat voxel lies on a planned leg (so
    inside the volume, in free air, above the terrain); without the live readings there are none."""
    from lfscan_cli.rl.survey_config import SurveyConfig

    seeing = plume_case(observe=True)
    floor = seeing.gas.sensor.floor_ppm_m
    counts = {}
    for rep, rev in ((0, 0), (2, 0), (0, 2)):
        pol = PlumeSurveyPolicy(seeing, survey=SurveyConfig(repeat_passes=rep, revisit_passes=rev))
        lead, fol, _, _ = fly(seeing, world, sorties=3, pol=pol)
        counts[rep, rev] = int((beam_excess(seeing, world, lead, fol) > floor).sum())
        if rev:
            assert pol.revisit[0] and pol.repeat_legs[0]  # the last sortie began with the revisits
            off = pol.offsets[pol.bearing[0]]
            for k in pol.repeat_legs[0]:
                for v in pol.legs[0][k]:
                    for p in (v, v + off):
                        assert all(0 <= p[d] < world.occupied.shape[d] for d in range(3))
                        assert not world.occupied[tuple(p)]
    assert counts[2, 0] >= 1.3 * counts[0, 0] > 10
    assert counts[0, 2] >= 2 * counts[0, 0]
    blind = PlumeSurveyPolicy(plume_case())
    fly(plume_case(), world, sorties=2, pol=blind)
    assert not blind.repeat_legs[0] and not blind.hot[0] and not blind.revisit[0]


def test_a_continued_campaign_revisits_from_the_carried_readings(world):
    """`lfscan fly --continue` builds a new policy object: given the voxels where earlier sorties read
    the plume (`carry_readings`, from their beams.csv), its first plan starts with revisits of the
    same segments the campaign's own object would have flown."""
    seeing = plume_case(observe=True)
    first = PlumeSurveyPolicy(seeing)

    class Continued:
        """Sortie 1 by `first`; sortie 2 by a new object that only has first's readings."""

        def __init__(self):
            self.cur, self.sorties = first, 0

        def reset(self, mask):
            self.sorties += 1
            if self.sorties == 2:
                hits = np.concatenate([seg for seg, _ in first.revisit[0]])
                self.cur = PlumeSurveyPolicy(seeing)
                self.cur.carry_readings(hits)
            self.cur.reset(mask)

        def act(self, obs, st):
            a = self.cur.act(obs, st)
            if self.sorties == 2 and self.path2 is None:
                self.path2 = self.cur.paths[0].copy()  # sortie 2's path as planned at its first step
            return a

        path2 = None

        @property
        def legs(self):
            return self.cur.legs

    pol = Continued()
    fly(seeing, world, sorties=2, pol=pol)
    assert first.revisit[0], "sortie 1 read the plume"
    second = pol.cur
    want = {tuple(v) for seg, _ in first.revisit[0] for v in seg}
    got = {tuple(v) for seg, _ in second.revisit[0] for v in seg}
    assert want <= got
    # Sortie 2's plan starts with the revisits (each segment twice: there and back).
    n_first = sum(2 * len(seg) for seg, _ in second.revisit[0])
    start = pol.path2[:n_first]
    assert {tuple(v) for v in start} == got
    assert second.carried_hits is None  # used once


def test_gas_targets_flies_the_sorties_in_sequence(world):
    """benchmarks/gas_targets.py's campaign: one pair, sortie after sortie from the same launch, the
    map carried over (the second sortie flies other legs), beam times increasing throughout."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "gas_targets.py"
    spec = importlib.util.spec_from_file_location("gas_targets_under_test", path)
    gt = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gt)
    cfg = env_config(200.0)
    pol = gt.load_policy_by_name("plume-survey-blind", dataclasses.replace(cfg, gas=None), cfg.gas)
    info: dict = {}
    t, lead, fol = gt.fly_campaign(
        pol,
        dataclasses.replace(cfg, gas=None),
        world,
        sorties=2,
        seed=5,
        speed_mps=4.0,
        rate_hz=5.0,
        t0=1.7e9,
        info=info,
    )
    assert info["sortie_end"] == ["return", "return"] and info["map_lost"] == 0
    assert np.all(np.diff(t) > 0)
    assert len(t) == 5 * sum(info["sortie_steps"])  # one sample per 0.2 s of every step flown

    # The plan now held is the second sortie's: it starts several legs into the full plan.
    def ends(leg):
        return frozenset([tuple(leg[0]), tuple(leg[-1])])

    _, full = pol.plan_legs(world.occupied, np.array(wind_to_unit(200.0)))
    assert [ends(g) for g in full].index(ends(pol.legs[0][0])) >= 4


# --- [survey]: the release area and the planes as a user setting (rl/survey_config.py) --------------


def _leg_positions(legs, down):
    """(along-wind, crosswind) metres of every leader voxel centre of `legs`."""
    p = np.concatenate([leg[:, :2] for leg in legs]).astype(float) * WORLD.voxel_m + 0.5 * WORLD.voxel_m
    return p @ down, p @ np.array([-down[1], down[0]])


def test_survey_release_area_moves_the_transects(world):
    from lfscan_cli.rl.survey_config import SurveyConfig

    down = np.array(wind_to_unit(270.0))  # the wind from the west: downwind is east, crosswind south
    cfg = env_config(270.0)
    one = SurveyConfig(release_north_m=(20.0, 40.0), release_east_m=(8.0, 24.0), planes_m=(8.0, 20.0))
    two = dataclasses.replace(one, release_north_m=(80.0, 100.0), release_east_m=(30.0, 46.0))
    a_along, a_cross = _leg_positions(
        PlumeSurveyPolicy(cfg, survey=one).plan_legs(world.occupied, down)[1], down
    )
    b_along, b_cross = _leg_positions(
        PlumeSurveyPolicy(cfg, survey=two).plan_legs(world.occupied, down)[1], down
    )
    # The planes are 8 and 20 m downwind (east) of the area's centre (east 16 m): east 24 and 36 m;
    # later sorties' planes between them (30 m) and one beyond (48 m). Voxel centres: within 2 m.
    planes = np.array([24.0, 36.0, 30.0, 48.0])
    assert (np.abs(a_along[:, None] - planes[None]).min(axis=1) <= 2.01).all()
    assert abs(np.median(b_along) - np.median(a_along) - 22.0) <= 4.0
    # Across the wind (south), the beams span the area's 20 m and the 21 m margin on both sides: the
    # leader's line 62 m less the follower's 12 m offset, centred on the area.
    assert abs(np.median(b_cross) - np.median(a_cross) - (-60.0)) <= 6.0
    assert 44.0 <= np.ptp(a_cross) <= 54.0
    # The same area as latitude and longitude plans the same transects.
    import pymap3d

    lat0, lon0, alt0 = world.origin_lla
    lat, lon, _ = pymap3d.ned2geodetic(np.array([20.0, 40.0]), np.array([8.0, 24.0]), 0.0, lat0, lon0, alt0)
    by_lla = SurveyConfig(release_lat_deg=tuple(lat), release_lon_deg=tuple(lon), planes_m=(8.0, 20.0))
    local = by_lla.in_world(world)
    assert np.allclose(local.release_north_m, (20.0, 40.0), atol=0.05)
    assert np.allclose(local.release_east_m, (8.0, 24.0), atol=0.3)
    c_along, _ = _leg_positions(PlumeSurveyPolicy(cfg, survey=local).plan_legs(world.occupied, down)[1], down)
    assert abs(np.median(c_along) - np.median(a_along)) < 0.5


@pytest.mark.parametrize("from_deg", [20.0, 160.0, 250.0])
def test_survey_targets_stay_inside_and_above_terrain(world, from_deg):
    """A user's area near the world's edge: legs that would leave the world are cut, every leader and
    follower voxel is inside, free and on or above the ground."""
    from lfscan_cli.rl.survey_config import SurveyConfig

    survey = SurveyConfig(release_north_m=(100.0, 126.0), release_east_m=(2.0, 30.0), margin_m=40.0)
    cfg = env_config(from_deg)
    pol = PlumeSurveyPolicy(cfg, survey=survey)
    b, legs = pol.plan_legs(world.occupied, np.array(wind_to_unit(from_deg)))
    assert legs
    off = formation_offsets_table(cfg.spacing_vox)[b]
    shape, ground = np.array(world.shape), world.ground_top_vox()
    for leg in legs:
        for v in (leg, leg + off):
            assert (v >= 0).all() and (v < shape).all()
            assert not world.occupied[v[:, 0], v[:, 1], v[:, 2]].any()
            assert (v[:, 2] >= ground[v[:, 0], v[:, 1]]).all()


def test_survey_config_refuses_bad_settings(world):
    from lfscan_cli.config import from_dict
    from lfscan_cli.rl.survey_config import SurveyConfig

    with pytest.raises(ConfigError, match=r"unknown key\(s\) in \[survey\]: planes"):
        from_dict(SurveyConfig, {"planes": [10.0]})
    with pytest.raises(ConfigError, match="release_east_m must be given with release_north_m"):
        SurveyConfig(release_north_m=(10.0, 20.0))
    with pytest.raises(ConfigError, match="low <= high"):
        SurveyConfig(release_north_m=(30.0, 20.0), release_east_m=(1.0, 2.0))
    with pytest.raises(ConfigError, match="at least one plane"):
        SurveyConfig(planes_m=())
    with pytest.raises(ConfigError, match="outside the world"):
        SurveyConfig(release_north_m=(120.0, 140.0), release_east_m=(10.0, 20.0)).in_world(world)
    with pytest.raises(ConfigError, match="release_lat_deg .* outside the world"):
        SurveyConfig(release_lat_deg=(10.0, 10.001), release_lon_deg=(8.0, 8.001)).in_world(world)


def test_fly_takes_the_survey_table(run_cli, tmp_path):
    """`lfscan fly --baseline plume-survey --gas PLUME.toml --config FILE` with a [survey] table: the
    flight's policy surveys that area (and summary.json will record it); a bad table, or a [survey]
    for another policy, is one line on stderr and exit 1 before anything flies."""
    from pathlib import Path

    from lfscan_cli.flight.request import FlyRequest

    repo = Path(__file__).resolve().parents[2]
    gas, world_file = repo / "examples" / "plume.toml", repo / "examples" / "world.npz"
    table = {"release_north_m": [54.0, 74.0], "release_east_m": [10.0, 30.0], "planes_m": [10.0, 30.0]}
    plan = FlyRequest(
        sitl=True, baseline="plume-survey", gas_file=gas, world_file=world_file, tables={"survey": table}
    ).resolve()
    pol = plan.inputs.policy
    assert isinstance(pol, PlumeSurveyPolicy) and pol.survey.release_north_m == (54.0, 74.0)
    assert plan.inputs.info["survey"]["planes_m"] == [10.0, 30.0]
    for body, said in (
        ("[survey]\nrelease_north_m = [54.0, 74.0]\nrelease_east_m = [100.0, 300.0]\n", "outside the world"),
        ("[survey]\nplanes_downwind = [10.0]\n", "unknown key"),
        ("[survey]\nmargin_m = -3.0\n", "survey.margin_m"),
    ):
        f = tmp_path / "survey.toml"
        f.write_text(body)
        r = run_cli(
            "fly", "--sitl", "--baseline", "plume-survey", "--gas", gas, "--world", world_file, "--config", f
        )
        assert r.code == 1 and said in r.err and len(r.err.strip().splitlines()) == 1, r.err
    f.write_text("[survey]\nplanes_m = [10.0]\n")
    r = run_cli("fly", "--sitl", "--baseline", "greedy", "--world", world_file, "--config", f)
    assert r.code == 1 and "[survey]" in r.err and len(r.err.strip().splitlines()) == 1, r.err
    # The shipped site file (examples/survey_site.toml: a box around examples/plume.toml's vent).
    site = FlyRequest(
        sitl=True,
        baseline="plume-survey",
        gas_file=gas,
        world_file=world_file,
        config_file=repo / "examples" / "survey_site.toml",
    ).resolve()
    assert site.inputs.policy.survey.release_north_m == (54.0, 74.0)
    assert site.inputs.policy.survey.release_east_m == (10.0, 30.0)


@pytest.mark.parametrize("from_deg", [30.0, 300.0])
def test_near_planes_cross_a_weak_plume_deep_in_the_area(world, from_deg):
    """A weak release (0.15 g/s, class C, 7 m/s) 48 m upwind of the world's centre, deep in the
    envelope: its plume falls under a beam's 6 ppm*m within a few tens of metres. The default planes
    (8 m apart from inside the area) cross it in one sortie; session 4's layout (5 planes from 12 m
    upwind of the world's centre, here as a [survey] setting) does not."""
    from lfscan_cli.rl.survey_config import SurveyConfig

    wn, we = wind_to_unit(from_deg)
    n, e = 64.0 - 48.0 * wn - 8.0 * we, 64.0 - 48.0 * we + 8.0 * wn
    wind = WindConfig(speed_mps=7.0, from_deg=from_deg, stability="C")
    gas = GasConfig(sources=(SourceConfig(north_m=n, east_m=e, rate_g_s=0.15),), wind=wind)
    cfg = EnvConfig(world=WORLD, procedural=False, max_steps=400, gas=gas)
    session4 = SurveyConfig(planes_m=(29.6, 41.6, 53.6, 65.6, 77.6), margin_m=20.8)
    above = []
    for survey in (None, session4):
        lead, fol, _, _ = fly(cfg, world, pol=PlumeSurveyPolicy(cfg, survey=survey))
        above.append(int((beam_excess(cfg, world, lead, fol) > 6.0).sum()))
    assert above[0] >= 5 and above[1] < above[0], above
