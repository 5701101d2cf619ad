"""Issue 11 targets: emission-rate error and reconstruction correlation over seeded plumes, per policy.

    .venv/bin/python benchmarks/gas_targets.py [--cases 24] [--sorties 2] [--policies default,lawnmower]

Each case is a held-out world (world seed 1e9 + k, never a training world) with one seeded plume:
stability C, D or E, wind 2-8 m/s from any direction, rate 0.1-5 g/s (log-uniform), the source
0.5-2 m above the ground 32-51 m upwind of the world's centre (+-19 m across the wind: a campaign is
planned around where the release is, so its plume crosses the surveyed area; the policies do not
know where it is), meandering 5 deg and puffs 0.3 (so the plume the
beams see is not the model the inversion fits). Each policy flies a campaign of `--sorties` sorties of
the env in that world, one after another from the same launch with the measured map carried over
(see `fly_campaign`; since session 4 - `--parallel-sorties` flies them as before, independent episodes
from different spawns); the beams are taken along every step's motion at the sensor's rate
(step time = voxel edge / `--speed-mps`; the follower flies an orbit's arc), with the sensor model of
`[gas.sensor]` (1 ppm*m + 2 %, 5 ppm*m floor) and only where the line of sight is clear. Then
the reconstruction and the emission estimates run on those beams (the mean wind speed and direction
given, as a met station reads them; the stability class fitted among `--classes`, default C-E, or
given with `--stability-given`). A policy that observes gas (policies/plume) flies an env that
carries the case's steady plume. Printed: per case and per policy the relative emission error
(inversion; mass balance corrected and raw), whether the 95 % interval holds the truth, and the
field's correlation with the truth (the time-averaged plume on the voxels the beams crossed; the
model-based reconstruction, and the tomographic one alone); then the table, where a plume no beam
crossed counts as a 100 % error in the "all" column. The same campaign machinery writes the example files with `--write-examples DIR`.
`--release-height-m H` raises every case's release to H m above the ground (a vent stack), and
`--height-given` tells the analysis that height (`gas flux --source-height-m`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lfscan_cli.gas.beams import BeamSimulator  # noqa: E402
from lfscan_cli.gas.config import GasConfig, SourceConfig, TurbulenceConfig, WindConfig  # noqa: E402


def fly_campaign(
    policy,
    env_config,
    world,
    *,
    sorties: int,
    seed: int,
    speed_mps: float,
    rate_hz: float,
    t0: float,
    parallel: bool = False,
    info: dict | None = None,
):
    """(t_s, leader_m, follower_m): positions at the sensor's rate along a campaign of `sorties`.

    Sequential (the default since session 4): ONE pair flies the sorties one after another in one env,
    as an operator flies a campaign: sortie 1 from the env's seeded spawn; every later sortie from the
    same launch voxel and bearing, fresh batteries, step 0, with the measured map (and, for a policy
    that observes gas, the env's gas memory) of the sorties before carried over (`env.next_sortie`,
    what the training env's `campaign_sorties` does; the last beam's excess starts at 0). A sortie ends when the policy chooses return (the env is not stepped: the pair flies home,
    no beams), one step before the env's step limit, or when the env ends it (a depleted battery: the
    env then resets the map, so the sorties after that one start on a fresh map; counted in
    `info["map_lost"]`). The beams' times increase across sorties (a sortie starts 60 s after the last
    one's final step). `info` (a dict) receives the steps of each sortie and how each ended.

    `parallel=True` is the behaviour before session 4 (the numbers in benchmarks/gas_targets_results
    .jsonl): `sorties` independent episodes in parallel envs, each from its own spawn on an empty map,
    times offset by 1e4 s per episode.
    """
    if parallel:
        return _fly_parallel(
            policy, env_config, world, sorties=sorties, seed=seed, speed_mps=speed_mps, rate_hz=rate_hz, t0=t0
        )
    from lfscan_cli.env import BatchedScanEnv
    from lfscan_cli.env.actions import RETURN
    from lfscan_cli.env.config import config_for_world

    cfg = config_for_world(env_config, world)
    env = BatchedScanEnv(cfg, num_envs=1, seed=seed, world=world)
    obs = env.reset(seed=seed)
    st = env.state
    vm = world.voxel_m
    step_s = vm / speed_mps
    k = max(int(round(step_s * rate_hz)), 1)
    frac = (np.arange(k) + 1) / k
    ts, ls, fs = [], [], []
    t_next = t0
    info = info if info is not None else {}
    info.update(sortie_steps=[], sortie_end=[], map_lost=0)
    for s in range(sorties):
        if s > 0:  # as the training env's campaign (and a --continue flight): "last" starts at 0
            obs = env.next_sortie([0])
        policy.reset(np.ones(1, dtype=bool))
        steps, end = 0, "steps"
        while True:
            if env.step_idx[0] >= cfg.max_steps - 1:
                break
            l0 = st.leader_vox[0].copy()
            f0 = st.follower_vox[0].copy()
            actions = np.asarray(policy.act(obs, st), dtype=np.int64)
            if actions[0] == RETURN:
                end = "return"
                break
            obs, _, term, trunc = env.step(actions)
            steps += 1
            if term[0] or trunc[0]:
                end = "depleted" if term[0] else "truncated"
                info["map_lost"] += 1
                break
            seg = _segment(l0, f0, st.leader_vox[0].copy(), st.follower_vox[0].copy(), vm, frac)
            ts.append(t_next + frac * step_s)
            ls.append(seg[0])
            fs.append(seg[1])
            t_next += step_s
        info["sortie_steps"].append(steps)
        info["sortie_end"].append(end)
        t_next += 60.0
    if not ts:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(ts), np.concatenate(ls), np.concatenate(fs)


def _segment(l0, f0, l1, f1, vm: float, frac: np.ndarray):
    """(leader, follower) (k, 3) metres at the fractions `frac` of one step from voxels 0 to 1: straight
    lines, or, for an orbit (leader still, follower moved), the follower on its arc around the leader."""
    k = len(frac)
    a0, a1 = (l0 + 0.5) * vm, (l1 + 0.5) * vm
    b0, b1 = (f0 + 0.5) * vm, (f1 + 0.5) * vm
    lead = a0[None] + frac[:, None] * (a1 - a0)[None]
    if np.array_equal(l0, l1) and not np.array_equal(f0, f1):
        r0, r1 = b0 - a0, b1 - a0
        ang0, ang1 = math.atan2(r0[1], r0[0]), math.atan2(r1[1], r1[0])
        d = (ang1 - ang0 + math.pi) % (2 * math.pi) - math.pi
        rad = np.hypot(r0[0], r0[1])
        ang = ang0 + frac * d
        fol = np.stack([a0[0] + rad * np.cos(ang), a0[1] + rad * np.sin(ang), np.full(k, a0[2])], 1)
    else:
        fol = b0[None] + frac[:, None] * (b1 - b0)[None]
    return lead, fol


def _fly_parallel(
    policy, env_config, world, *, sorties: int, seed: int, speed_mps: float, rate_hz: float, t0: float
):
    """The campaign before session 4: `sorties` independent parallel episodes (different spawns)."""
    from lfscan_cli.env import BatchedScanEnv
    from lfscan_cli.env.config import config_for_world

    cfg = config_for_world(env_config, world)
    env = BatchedScanEnv(cfg, num_envs=sorties, seed=seed, world=world)
    obs = env.reset(seed=seed)
    policy.reset(np.ones(sorties, dtype=bool))
    vm = world.voxel_m
    step_s = vm / speed_mps
    k = max(int(round(step_s * rate_hz)), 1)
    frac = (np.arange(k) + 1) / k
    st = env.state
    active = np.ones(sorties, dtype=bool)
    ts, ls, fs = [], [], []
    step = 0
    while active.any():
        l0 = st.leader_vox.copy()
        f0 = st.follower_vox.copy()
        actions = policy.act(obs, st)
        obs, _, term, trunc = env.step(actions)
        done = term | trunc
        l1 = st.leader_vox.copy()
        f1 = st.follower_vox.copy()
        rows = np.flatnonzero(active & ~done & (actions != 8))  # 8 = return: the pair flies home
        for i in rows:
            lead, fol = _segment(l0[i], f0[i], l1[i], f1[i], vm, frac)
            ts.append(t0 + i * 1e4 + step * step_s + frac * step_s)
            ls.append(lead)
            fs.append(fol)
        active &= ~done
        step += 1
    if not ts:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(ts), np.concatenate(ls), np.concatenate(fs)


def make_case(k: int, world):
    """The seeded plume of case k in `world` (see the module docstring)."""
    from lfscan_cli.gas.plume import wind_to_unit

    rng = np.random.default_rng([11, k])
    x, y, z = world.shape
    vm = world.voxel_m
    ground = world.ground_top_vox()
    wind = WindConfig(
        speed_mps=float(rng.uniform(2.0, 8.0)),
        from_deg=float(rng.uniform(0, 360)),
        stability=str(rng.choice(["C", "D", "E"])),
    )
    wn, we = wind_to_unit(wind.from_deg)
    # As a campaign is planned: the release upwind of the surveyed area, so its plume crosses it.
    for _ in range(200):
        up = rng.uniform(0.25, 0.4) * min(x, y) * vm
        side = rng.uniform(-0.15, 0.15) * min(x, y) * vm
        n = 0.5 * x * vm - up * wn - side * we
        e = 0.5 * y * vm - up * we + side * wn
        i, j = int(n // vm), int(e // vm)
        if 0 <= i < x and 0 <= j < y and ground[i, j] < z - 4:
            break
    src = SourceConfig(
        north_m=float(n),
        east_m=float(e),
        height_m=float(rng.uniform(0.5, 2.0)),
        rate_g_s=float(np.exp(rng.uniform(np.log(0.1), np.log(5.0)))),
    )
    turb = TurbulenceConfig(meander_deg=5.0, meander_tau_s=60.0, puff_rel=0.3)
    return GasConfig(sources=(src,), wind=wind, turbulence=turb, seed=k)


def to_lla(world, p_m: np.ndarray) -> np.ndarray:
    import pymap3d

    lat0, lon0, alt0 = world.origin_lla
    lat, lon, alt = pymap3d.ned2geodetic(p_m[:, 0], p_m[:, 1], -p_m[:, 2], lat0, lon0, alt0)
    return np.stack([lat, lon, alt], 1)


def simulate_beams(gas: GasConfig, world, t, lead, fol):
    from lfscan_cli.gas.beamsfile import Beams
    from lfscan_cli.gas.plume import Plume

    sim = BeamSimulator(Plume(gas, world), world)
    y, ok = sim.measure(t, lead, fol)
    return Beams(t[ok], to_lla(world, lead[ok]), to_lla(world, fol[ok]), y[ok])


def station_record(gas: GasConfig, world, t_unix_s: np.ndarray, *, noise_deg: float = 3.0):
    """A met station's 1 Hz record of the case's wind over the campaign (30 s either side): the plume's
    direction with its meander plus `noise_deg` white noise, the speed with 10 % (`windfile.simulated_station`)."""
    from lfscan_cli.gas.plume import Plume
    from lfscan_cli.gas.windfile import simulated_station

    ts = np.arange(float(np.min(t_unix_s)) - 30.0, float(np.max(t_unix_s)) + 30.0, 1.0)
    rng = np.random.default_rng([gas.seed, 0x57A7])
    return simulated_station(Plume(gas, world), ts, rng, direction_noise_deg=noise_deg)


def evaluate_case(
    beams,
    gas: GasConfig,
    world,
    *,
    stability_given: bool = False,
    classes: str = "CDE",
    wind_record=None,
    source_height_m: float | None = None,
) -> dict:
    from lfscan_cli.errors import GasError
    from lfscan_cli.gas.analysis import truth_field
    from lfscan_cli.gas.flux import FluxConfig, estimate_emission
    from lfscan_cli.gas.reconstruct import ReconstructConfig, build_system, reconstruct_system, truth_metrics

    t_start = time.perf_counter()
    q = gas.sources[0].rate_g_s
    out = {"beams": len(beams)}
    try:
        rc = ReconstructConfig()
        system = build_system(beams, world, dilate_vox=rc.support_vox)
        rec = reconstruct_system(system, world, rc)
    except GasError as e:
        out["error"] = str(e)
        return out
    plume, true = truth_field(gas, world, beams.t_unix_s)
    m = truth_metrics(rec, true, world.voxel_m, plume.ppm_per_g_m3)
    out["correlation_tomo"] = m["correlation"]
    out["mass_recovery_tomo"] = m["mass_recovery"]
    # The analysis gets the mean wind speed and direction (a met station's reading), not the class
    # (the inversion fits it among `classes`, the campaign's stated envelope C-E; the mass balance's
    # wind profile takes class D's exponent), nor the meander, the puffs or the source.
    # --stability-given hands it the true class.
    mean_wind = gas.wind if stability_given else dataclasses.replace(gas.wind, stability="D")
    fc = FluxConfig(fit_stabilities=classes, source_height_m=source_height_m)
    est = estimate_emission(
        system,
        world,
        gas,
        mean_wind,
        stability=gas.wind.stability if stability_given else None,
        cfg=fc,
        rconfig=rc,
        rec=rec,
        wind_record=wind_record,
    )
    inv, mb, mbm = est["inversion"], est["mass_balance"], est["model_mass_balance"]
    # Model-based reconstruction: the fitted plume as the prior, the beams correct it where they reach.
    rec_m = est["model_reconstruction"]
    mm = truth_metrics(rec_m, true, world.voxel_m, plume.ppm_per_g_m3)
    out["correlation"] = mm["correlation"]
    out["mass_recovery"] = mm["mass_recovery"]
    free = ~world.occupied
    out["correlation_all_free"] = float(np.corrcoef(rec_m.excess_ppm[free], true[free])[0, 1])

    def rel(v):
        return (v - q) / q if v is not None and math.isfinite(v) else float("nan")

    out["method"] = est["method"]
    out["emission_g_s"] = est["emission_g_s"]
    out["emission_err"] = rel(est["emission_g_s"])
    out["ci95_g_s"] = est["ci95_g_s"]
    lo, hi = est["ci95_g_s"]
    out["ci_covers"] = bool(lo is not None and lo <= q <= hi)
    out["inversion_g_s"] = inv["emission_g_s"]
    out["inversion_ci95_g_s"] = inv["ci95_g_s"]
    out["inversion_ci95_bootstrap_g_s"] = inv["ci95_bootstrap_g_s"]
    out["inversion_err"] = rel(inv["emission_g_s"])
    out["mass_balance_g_s"] = mb["emission_g_s"]
    out["mass_balance_err"] = rel(mb["emission_g_s"])
    out["mass_balance_raw_err"] = rel(mb["emission_uncorrected_g_s"])
    out["model_mass_balance_err"] = rel(mbm["emission_g_s"])
    out["sampled_flux_share"] = mbm["sampled_flux_share"]
    s = plume.sources[0]
    out["source_offset_m"] = float(
        np.hypot(inv["source_north_m"] - s.north_m, inv["source_east_m"] - s.east_m)
    )
    out["source_height_fit_m"] = inv["source_height_m"]
    out["eval_seconds"] = time.perf_counter() - t_start
    out["stability_fit"] = inv["stability"]
    out["meander_fit_deg"] = inv["meander_deg"]
    out["direction_offset_fit_deg"] = inv["direction_offset_deg"]
    out["class_fits"] = inv["class_fits"]
    out["stability_share"] = inv["stability_share"]
    out["bootstrap_median_g_s"] = inv["bootstrap_median_g_s"]
    return out


def print_table(rows: list[dict], names: list[str]) -> None:
    """The README's target table from the per-case rows (a plume no beam saw counts as a 100 % miss)."""
    print(
        "| policy | plumes | beams per campaign (median) | crossed | emission: median abs error (crossed) "
        "| emission: median abs error (all; not crossed = 100 %) | within 20 % | 95 % CI covers the truth "
        "| correlation (model-based): median | correlation >= 0.8 (all cases) | tomographic only: >= 0.8 "
        "| mass balance corrected / raw: median abs error | sampled flux share (median) "
        "| inversion alone: median abs error (crossed) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in names:
        rr = [r for r in rows if r["policy"] == name]
        ok = [r for r in rr if "error" not in r]

        def fin(key, ok=ok):
            return np.array([r[key] for r in ok if r.get(key) is not None and math.isfinite(r[key])])

        # The headline estimate (`method` per row); rows saved before it existed carry the inversion.
        inv = np.abs(np.array([_headline_err(r) for r in ok if math.isfinite(_headline_err(r))]))
        inv_only = np.abs(fin("inversion_err"))
        all_inv = np.concatenate([inv, np.ones(len(rr) - len(ok))])
        corr, tomo = fin("correlation"), fin("correlation_tomo")
        cover = [r["ci_covers"] for r in ok if "ci_covers" in r]

        def pct(x: np.ndarray) -> str:
            return f"{np.median(x) * 100:.0f} %" if len(x) else "-"

        share = fin("sampled_flux_share")
        print(
            f"| {name} | {len(rr)} | {np.median([r['beams'] for r in rr]):.0f} | {len(ok)} | {pct(inv)} "
            f"| {pct(all_inv)} | {int(np.sum(inv <= 0.2))} of {len(rr)} | {sum(cover)} of {len(cover)} "
            f"| {np.median(corr) if len(corr) else float('nan'):.2f} | {int(np.sum(corr >= 0.8))} of {len(rr)} "
            f"| {int(np.sum(tomo >= 0.8))} of {len(rr)} "
            f"| {pct(np.abs(fin('mass_balance_err')))} / {pct(np.abs(fin('mass_balance_raw_err')))} "
            f"| {np.median(share) if len(share) else float('nan'):.2f} | {pct(inv_only)} |"
        )
        both = [
            r
            for r in ok
            if abs(_headline_err(r)) <= 0.2 and r.get("correlation") is not None and r["correlation"] >= 0.8
        ]
        print(
            f"<!-- {name}: error <= 20 % and correlation >= 0.8 in the same case: {len(both)} of {len(rr)} -->"
        )


def _headline_err(r: dict) -> float:
    v = r.get("emission_err", r.get("inversion_err"))
    return float(v) if v is not None else float("nan")


def rows_from_output(paths: list[Path]) -> list[dict]:
    """The per-case rows of saved runs: the JSON lines this script printed, or a `--json` file (a JSON
    list); several runs' outputs, the first row of a case and policy wins."""
    out, seen = [], set()
    for p in paths:
        text = p.read_text()
        rows = json.loads(text) if text.lstrip().startswith("[") else [
            json.loads(line) for line in text.splitlines() if line.startswith("{")
        ]  # fmt: skip
        for r in rows:
            if (r["case"], r["policy"]) not in seen:
                seen.add((r["case"], r["policy"]))
                out.append(r)
    return out


CALIBRATION_GRID = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5)


def print_calibration(rows: list[dict]) -> float | None:
    """Coverage of the headline's 95 % interval over the crossed rows (every policy's) for each model
    error of CALIBRATION_GRID, recomputed from each row's block-bootstrap interval of the inversion
    with the estimator's own rule (`flux._calibrated_ci`); the rule of `FluxConfig.model_error_rel`:
    the smallest value whose coverage is at least 95 %. Returns it (None when none reaches 95 %)."""
    from lfscan_cli.gas.flux import _calibrated_ci

    ok = [r for r in rows if "error" not in r and r.get("inversion_ci95_bootstrap_g_s") is not None]
    print(
        f"interval calibration over {len(ok)} crossed rows ({', '.join(sorted({r['policy'] for r in ok}))})"
    )
    print("| model error (log std) | 95 % CI holds the truth | median width (log hi/lo) |")
    print("|---|---|---|")
    chosen = None
    for s in CALIBRATION_GRID:
        cov, wid = 0, []
        for r in ok:
            lo, hi = _calibrated_ci(
                r["inversion_ci95_bootstrap_g_s"], r["inversion_g_s"], r["emission_g_s"], s
            )
            if lo is not None:
                cov += lo <= r["rate_g_s"] <= hi
                wid.append(math.log(hi / lo) if lo > 0 else float("inf"))
        frac = cov / len(ok) if ok else float("nan")
        print(
            f"| {s:g} | {cov} of {len(ok)} ({frac * 100:.1f} %) | {np.median(wid) if wid else float('nan'):.2f} |"
        )
        if chosen is None and frac >= 0.95:
            chosen = s
    print(f"smallest model error with coverage >= 95 %: {chosen}")
    return chosen


def load_policy_by_name(
    name: str, env_config, gas: GasConfig | None = None, *, parallel: bool = False, survey=None
):
    """A policy by name: a baseline (random, lawnmower, greedy, plume-survey), else a policy folder
    (policies/NAME or a path). The lawnmower of a sequential campaign resumes each sortie where the
    last one turned home (rl/campaign.py's ResumingLawnmower, as `lfscan eval --sorties`).
    plume-survey gets the case's mean wind (speed and direction, a met station's reading; the class
    is not given: D), never the source: its env config carries `gas` for the wind and, unless
    "plume-survey-blind", `observe` (the live beam readings, from the env's steady plume of the case);
    `survey`: its SurveyConfig (`--survey FILE`'s [survey] table; None: the defaults, the cases' envelope)."""
    from lfscan_cli.rl.campaign import ResumingLawnmower
    from lfscan_cli.rl.policy import load_policy, make_baseline

    if name in ("plume-survey", "plume-survey-blind"):
        if gas is None:
            raise SystemExit("plume-survey needs the case's wind")
        # The source is replaced by the config's default (a [gas] needs one; the survey never reads it).
        # "plume-survey" reads the laser live (observe: the env carries the case's steady plume and the
        # gas features tell the survey where it read excess); "-blind" flies the plan without it.
        wind = dataclasses.replace(gas.wind, stability="D")
        met = dataclasses.replace(
            gas, wind=wind, sources=(SourceConfig(),), observe=name == "plume-survey", observe_frame=False
        )
        from lfscan_cli.rl.baselines import make_baseline as make_survey

        return make_survey("plume-survey", dataclasses.replace(env_config, gas=met), 0, survey=survey)
    if name in ("random", "lawnmower", "greedy"):
        pol = make_baseline(name, env_config, 0)
        return ResumingLawnmower(pol) if name == "lawnmower" and not parallel else pol
    return load_policy(REPO / "policies" / name if not Path(name).exists() else name)


def campaign_env_config(pol, base_config, gas: GasConfig):
    """The env a policy flies a case in: a policy that observes gas gets the case's plume (steady, no
    draws: the env's beams feed its observation; the recorded beams come from the unsteady plume).
    Every other policy (plume-survey too: it reads the wind from its own config) flies the env
    without gas."""
    cfg = getattr(pol, "env_config", None)
    if cfg is None or cfg.gas is None or not cfg.gas.observe:
        return base_config
    case = dataclasses.replace(
        gas,
        observe=True,
        observe_frame=cfg.gas.observe_frame,
        r_gas_log=cfg.gas.r_gas_log,
        r_gas_per_ppm_m=cfg.gas.r_gas_per_ppm_m,
        r_gas_found=cfg.gas.r_gas_found,
        r_gas_high=cfg.gas.r_gas_high,
        episode=dataclasses.replace(cfg.gas.episode, randomize=False),
    )
    return dataclasses.replace(cfg, gas=case)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=24)
    ap.add_argument("--first-case", type=int, default=0)
    ap.add_argument("--sorties", type=int, default=2)
    ap.add_argument(
        "--policies",
        default="default,lawnmower",
        help="comma-separated: plume-survey, plume, lawnmower, default, ...",
    )
    ap.add_argument(
        "--parallel-sorties",
        action="store_true",
        help="the campaign before session 4: sorties as independent parallel episodes on empty maps",
    )
    ap.add_argument("--survey", type=Path, default=None, help="plume-survey's [survey] table from this TOML")
    ap.add_argument("--speed-mps", type=float, default=4.0)
    ap.add_argument("--rate-hz", type=float, default=5.0)
    ap.add_argument("--json", type=Path, default=None, help="write every case's numbers here")
    ap.add_argument(
        "--stability-given", action="store_true", help="give the analysis the true stability class"
    )
    ap.add_argument("--classes", default="CDE", help="stability classes the inversion fits among")
    ap.add_argument(
        "--turbulence",
        choices=("as-cased", "no-meander", "no-puffs", "steady"),
        default="as-cased",
        help="diagnosis: the cases' plumes without their meander, puffs or both",
    )
    ap.add_argument(
        "--remeasure",
        type=int,
        default=0,
        help="diagnosis: the flight's beam positions measured N more times, 5,000 s apart (independent "
        "meander and puffs), all beams analysed together",
    )
    ap.add_argument(
        "--wind-record",
        action="store_true",
        help="give the analysis a met station's 1 Hz record of the wind too (station_record; as gas flux --wind-file)",
    )
    ap.add_argument(
        "--station-noise-deg",
        type=float,
        default=3.0,
        help="with --wind-record: the readings' direction noise",
    )
    ap.add_argument(
        "--release-height-m",
        type=float,
        default=None,
        help="every case's source this high above the ground (a vent stack; default: 0.5-2 m as cased)",
    )
    ap.add_argument(
        "--height-given",
        action="store_true",
        help="with --release-height-m: the analysis is told the height (gas flux --source-height-m)",
    )
    ap.add_argument("--write-examples", type=Path, default=None, help="write examples/gas files and stop")
    ap.add_argument(
        "--table-from", type=Path, nargs="+", default=None, help="print the table from saved outputs"
    )
    ap.add_argument(
        "--calibrate",
        action="store_true",
        help="with --table-from: the intervals' coverage per model error (FluxConfig.model_error_rel)",
    )
    args = ap.parse_args()
    if args.height_given and args.release_height_m is None:
        ap.error("--height-given needs --release-height-m")

    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.world.grid import generate_world

    pol0 = load_policy(REPO / "policies" / "default")
    env_config = pol0.env_config
    if args.write_examples is not None:
        return write_examples(args, env_config)
    names = args.policies.split(",")
    survey = None
    if args.survey is not None:
        from lfscan_cli.rl.survey_config import load_survey_file

        survey = load_survey_file(args.survey)
    if args.table_from:
        rows = rows_from_output(args.table_from)
        if args.calibrate:
            print_calibration(rows)
            return 0
        print_table(rows, names)
        return 0
    rows = []
    for k in range(args.first_case, args.first_case + args.cases):
        world = generate_world(env_config.world, int(1e9) + k)
        gas = make_case(k, world)
        if args.release_height_m is not None:
            src = dataclasses.replace(gas.sources[0], height_m=args.release_height_m)
            gas = dataclasses.replace(gas, sources=(src,))
        if args.turbulence != "as-cased":
            t = gas.turbulence
            t = dataclasses.replace(
                t,
                meander_deg=t.meander_deg if args.turbulence == "no-puffs" else 0.0,
                puff_rel=t.puff_rel if args.turbulence == "no-meander" else 0.0,
            )
            gas = dataclasses.replace(gas, turbulence=t)
        for name in names:
            pol = load_policy_by_name(name, env_config, gas, parallel=args.parallel_sorties, survey=survey)
            t0 = time.perf_counter()
            flown: dict = {}
            t, lead, fol = fly_campaign(
                pol,
                campaign_env_config(pol, env_config, gas),
                world,
                sorties=args.sorties,
                seed=k,
                speed_mps=args.speed_mps,
                rate_hz=args.rate_hz,
                t0=1.7e9 + k * 1e5,
                parallel=args.parallel_sorties,
                info=flown,
            )
            beams = simulate_beams(gas, world, t, lead, fol)
            if args.remeasure:
                from lfscan_cli.gas.beamsfile import Beams

                parts = [beams] + [
                    simulate_beams(gas, world, t + 5000.0 * d, lead, fol)
                    for d in range(1, args.remeasure + 1)
                ]
                beams = Beams(
                    *(
                        np.concatenate([getattr(b, f) for b in parts])
                        for f in ("t_unix_s", "leader_lla", "follower_lla", "ppm_m")
                    )
                )
            record = None
            if args.wind_record:
                record = station_record(gas, world, beams.t_unix_s, noise_deg=args.station_noise_deg)
            r = evaluate_case(
                beams,
                gas,
                world,
                stability_given=args.stability_given,
                classes=args.classes,
                wind_record=record,
                source_height_m=args.release_height_m if args.height_given else None,
            )
            r.update(
                case=k,
                policy=name,
                rate_g_s=gas.sources[0].rate_g_s,
                wind_mps=gas.wind.speed_mps,
                stability=gas.wind.stability,
                seconds=time.perf_counter() - t0,
                wind_record=args.wind_record,
                **flown,
            )
            rows.append(r)
            print(
                json.dumps({kk: (round(v, 4) if isinstance(v, float) else v) for kk, v in r.items()}),
                flush=True,
            )
    print()
    print_table(rows, names)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def write_examples(args, env_config) -> int:
    """examples/gas: beams.csv of a lawnmower campaign in examples/world.npz with examples/plume.toml,
    the site's met station's record of it (wind.csv), and a synthetic real flight (flight.tlog at 5 Hz, the follower 1 s behind) with its sensor log."""
    from lfscan_cli.gas.beamsfile import write_beams
    from lfscan_cli.gas.config import load_gas_config
    from lfscan_cli.gas.plume import Plume
    from lfscan_cli.gas.windfile import write_wind
    from lfscan_cli.logs.tlog_writer import TlogWriter
    from lfscan_cli.world.grid import load_world

    out = args.write_examples
    out.mkdir(parents=True, exist_ok=True)
    world = load_world(REPO / "examples" / "world.npz")
    gas = load_gas_config(REPO / "examples" / "plume.toml")
    pol = load_policy_by_name("lawnmower", env_config)
    t, lead, fol = fly_campaign(
        pol, env_config, world, sorties=1, seed=3, speed_mps=4.0, rate_hz=5.0, t0=1.76e9
    )
    beams = simulate_beams(gas, world, t, lead, fol)
    write_beams(out / "beams.csv", beams)
    write_wind(out / "wind.csv", station_record(gas, world, beams.t_unix_s))
    # A 'real' flight: the leader's path from the same campaign (first 150 s), the follower 1 s late.
    sel = t < t[0] + 150.0
    tt, la, fo = t[sel], lead[sel], fol[sel]
    tl = np.arange(tt[0], tt[-1], 0.2)
    la_i = np.stack([np.interp(tl, tt, la[:, j]) for j in range(3)], 1)
    fo_i = np.stack([np.interp(tl - 1.0, tt, fo[:, j]) for j in range(3)], 1)
    lla_l, lla_f = to_lla(world, la_i), to_lla(world, fo_i)
    with TlogWriter(out / "flight.tlog") as w:
        for i, ti in enumerate(tl):
            for sid, lla in ((1, lla_l[i]), (2, lla_f[i])):
                msg = w.mav(sid).global_position_int_encode(
                    int((ti - tl[0]) * 1000),
                    int(lla[0] * 1e7),
                    int(lla[1] * 1e7),
                    int(lla[2] * 1000),
                    int((lla[2] - world.origin_lla[2]) * 1000),
                    0,
                    0,
                    0,
                    0,
                )
                w.send(float(ti) + 0.001 * sid, msg, sysid=sid)
    ts = np.arange(tl[0] + 3.0, tl[-1] - 3.0, 0.1)
    li = np.stack([np.interp(ts, tl, la_i[:, j]) for j in range(3)], 1)
    fi = np.stack([np.interp(ts, tl, fo_i[:, j]) for j in range(3)], 1)
    y, ok = BeamSimulator(Plume(gas, world), world).measure(ts, li, fi)
    offset = 2.5  # the sensor's clock is 2.5 s behind the tlog's
    lines = ["t_unix_s,ppm_m"] + [
        f"{a - offset:.3f},{b:.3f}" if o else f"{a - offset:.3f}," for a, b, o in zip(ts, y, ok, strict=True)
    ]
    (out / "sensor.csv").write_text("\n".join(lines) + "\n")
    print(
        f"wrote {out}/beams.csv ({len(beams)} beams), flight.tlog, sensor.csv ({len(ts)} readings, offset {offset} s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
