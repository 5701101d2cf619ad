"""Why a case's reconstruction correlates poorly with the true field: the fitted plume against oracles.

    .venv/bin/python benchmarks/gas_correlation_diagnosis.py [--first-case 1000] [--cases 48]
        [--sorties 3] [--policies plume-survey] [--json rows.jsonl]

For each case of benchmarks/gas_targets.py (the same worlds, plumes, campaigns and beams) it fits the
plume as `lfscan gas flux` does (the mean wind given, the class fitted among C-E) and prints the
correlation with the true field, over the voxels the beams crossed (the target table's), of:

- `prior`: the fitted plume on the voxels (`flux.model_field`), the model-based reconstruction's prior;
- `model_based`: the model-based reconstruction (what the target table reports);
- `oracle_all`: the plume with the true position, height, class and rate (the fitted meander);
- `oracle_position`: the fitted plume moved to the true position and height (class, rate, meander and
  direction offset as fitted);
- the source's position error split along the wind and across it (metres), and `top5_share`: the share
  of the true field's sum of squares over the crossed voxels that its five largest voxels hold (near
  1: the correlation is decided by the few voxels next to the source).

Then the counts of correlation >= 0.8 per column. Use dev cases (1000+), not the held-out 0-47.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gas_targets as gt  # noqa: E402


def diagnose(beams, gas, world) -> dict:
    from lfscan_cli.errors import GasError
    from lfscan_cli.gas import flux
    from lfscan_cli.gas.analysis import truth_field
    from lfscan_cli.gas.plume import wind_to_unit
    from lfscan_cli.gas.reconstruct import ReconstructConfig, _corr, build_system, reconstruct_system

    rc = ReconstructConfig()
    try:
        system = build_system(beams, world, dilate_vox=rc.support_vox)
        rec = reconstruct_system(system, world, rc)
    except GasError as e:
        return {"error": str(e)}
    _, true = truth_field(gas, world, beams.t_unix_s)
    obs = rec.observed
    wind = dataclasses.replace(gas.wind, stability="D")
    inv = flux.invert_source(system, world, gas, wind, cfg=flux.FluxConfig(fit_stabilities="CDE"))
    prior = flux.model_field(inv, world, gas, wind)
    rec_m = reconstruct_system(system, world, rc, prior_ppm=prior, check_plume=False)
    s = gas.sources[0]
    at_true = {"source_north_m": s.north_m, "source_east_m": s.east_m, "source_height_m": s.height_m}
    oracle_all = dict(inv, **at_true, emission_g_s=s.rate_g_s, stability=gas.wind.stability)
    oracle_all["direction_offset_deg"] = 0.0
    oracle_pos = dict(inv, **at_true)
    wn, we = wind_to_unit(gas.wind.from_deg)
    dn, de = inv["source_north_m"] - s.north_m, inv["source_east_m"] - s.east_m
    t2 = np.sort(true[obs] ** 2)[::-1]
    return {
        "prior": _corr(prior[obs], true[obs]),
        "model_based": _corr(rec_m.excess_ppm[obs], true[obs]),
        "tomographic": _corr(rec.excess_ppm[obs], true[obs]),
        "oracle_all": _corr(flux.model_field(oracle_all, world, gas, wind)[obs], true[obs]),
        "oracle_position": _corr(flux.model_field(oracle_pos, world, gas, wind)[obs], true[obs]),
        "along_wind_error_m": float(dn * wn + de * we),
        "across_wind_error_m": float(-dn * we + de * wn),
        "height_error_m": float(inv["source_height_m"] - s.height_m),
        "stability": f"{inv['stability']} (true {gas.wind.stability})",
        "direction_offset_deg": inv["direction_offset_deg"],
        "top5_share": float(t2[:5].sum() / t2.sum()) if t2.sum() > 0 else float("nan"),
        "emission_err": inv["emission_g_s"] / s.rate_g_s - 1.0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--first-case", type=int, default=1000)
    ap.add_argument("--cases", type=int, default=48)
    ap.add_argument("--sorties", type=int, default=3)
    ap.add_argument("--policies", default="plume-survey")
    ap.add_argument("--json", type=Path, default=None, help="write every case's row here (JSON lines)")
    args = ap.parse_args()
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.world.grid import generate_world

    env_config = load_policy(gt.REPO / "policies" / "default").env_config
    cols = ("prior", "model_based", "tomographic", "oracle_all", "oracle_position")
    out = args.json.open("w") if args.json else None
    for name in args.policies.split(","):
        rows = []
        for k in range(args.first_case, args.first_case + args.cases):
            world = generate_world(env_config.world, int(1e9) + k)
            gas = gt.make_case(k, world)
            pol = gt.load_policy_by_name(name, env_config, gas)
            t, lead, fol = gt.fly_campaign(
                pol,
                gt.campaign_env_config(pol, env_config, gas),
                world,
                sorties=args.sorties,
                seed=k,
                speed_mps=4.0,
                rate_hz=5.0,
                t0=1.7e9 + k * 1e5,
            )
            r = dict(case=k, policy=name, **diagnose(gt.simulate_beams(gas, world, t, lead, fol), gas, world))
            rows.append(r)
            print(json.dumps(r), flush=True)
            if out:
                out.write(json.dumps(r) + "\n")
                out.flush()
        ok = [r for r in rows if "error" not in r]
        print(f"\n{name}, cases {args.first_case}-{args.first_case + args.cases - 1}: {len(ok)} crossed")
        for c in cols:
            v = np.array([r[c] if r[c] == r[c] else 0.0 for r in ok])
            print(f"  {c:16s} median {np.median(v):.3f}   >= 0.8 in {int((v >= 0.8).sum())} of {len(ok)}")
        low = [r for r in ok if r["model_based"] < 0.8]
        if low:
            along = np.median([abs(r["along_wind_error_m"]) for r in low])
            across = np.median([abs(r["across_wind_error_m"]) for r in low])
            good = [r for r in ok if r["model_based"] >= 0.8]
            g_al = np.median([abs(r["along_wind_error_m"]) for r in good]) if good else math.nan
            g_ac = np.median([abs(r["across_wind_error_m"]) for r in good]) if good else math.nan
            print(
                f"  source error, median |along| / |across| wind: {along:.1f} / {across:.1f} m in the "
                f"{len(low)} cases below 0.8, {g_al:.1f} / {g_ac:.1f} m in the others"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
