"""Dev only (cases >= 1000): an ideal curtain flight - stacked crosswind transects downwind of the true
source, terrain-following - to develop the emission estimators before a plume-crossing policy exists.

    .venv/bin/python benchmarks/gas_dev_curtain.py --first-case 1000 --cases 12 [--out rows.jsonl]

The pair flies crosswind at `--distances-m` downwind of the source, `--levels` voxel layers above the
local ground (voxel centres), the follower trailing the leader by `--baseline-m` along the transect, at
4 m/s with the sensor at 5 Hz. Per case: `gas_targets.evaluate_case` on those beams (one JSON line).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import gas_targets as gt  # noqa: E402


def curtain(
    gas, world, *, distances_m, levels, baseline_m=12.0, half_width_m=45.0, speed_mps=4.0, rate_hz=5.0
):
    from lfscan_cli.gas.plume import wind_to_unit

    wn, we = wind_to_unit(gas.wind.from_deg)
    s = gas.sources[0]
    vm = world.voxel_m
    x, y, z = world.shape
    ground = world.ground_top_vox()
    ds = speed_mps / rate_hz
    ts, ls, fs = [], [], []
    t = 1.7e9
    for d in distances_m:
        cn, ce = s.north_m + d * wn, s.east_m + d * we
        for lev in levels:
            for sgn in (1, -1):
                c = np.arange(-half_width_m, half_width_m, ds) * sgn
                pn, pe = cn - c * we, ce + c * wn
                fn, fe = pn + sgn * baseline_m * we, pe - sgn * baseline_m * wn
                i = np.clip((pn // vm).astype(int), 0, x - 1)
                j = np.clip((pe // vm).astype(int), 0, y - 1)
                fi = np.clip((fn // vm).astype(int), 0, x - 1)
                fj = np.clip((fe // vm).astype(int), 0, y - 1)
                lu = (ground[i, j] + lev + 0.5) * vm
                fu = (ground[fi, fj] + lev + 0.5) * vm
                inside = (pn > 0) & (pn < x * vm) & (pe > 0) & (pe < y * vm) & (fn > 0) & (fn < x * vm)
                inside &= (fe > 0) & (fe < y * vm) & (lu < z * vm) & (fu < z * vm)
                n = int(inside.sum())
                ts.append(t + np.arange(n) / rate_hz)
                t += n / rate_hz + 5.0
                ls.append(np.stack([pn, pe, lu], 1)[inside])
                fs.append(np.stack([fn, fe, fu], 1)[inside])
    return np.concatenate(ts), np.concatenate(ls), np.concatenate(fs)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--first-case", type=int, default=1000)
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--distances-m", default="25,50")
    ap.add_argument("--levels", default="0,1,2")
    ap.add_argument("--stability-given", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.first_case < 1000:
        raise SystemExit("dev cases only: --first-case >= 1000")
    from lfscan_cli.rl.policy import load_policy
    from lfscan_cli.world.grid import generate_world

    env_config = load_policy(REPO / "policies" / "default").env_config
    dist = [float(v) for v in args.distances_m.split(",")]
    levels = [int(v) for v in args.levels.split(",")]
    rows = []
    for k in range(args.first_case, args.first_case + args.cases):
        world = generate_world(env_config.world, int(1e9) + k)
        gas = gt.make_case(k, world)
        t, lead, fol = curtain(gas, world, distances_m=dist, levels=levels)
        beams = gt.simulate_beams(gas, world, t, lead, fol)
        t0 = time.perf_counter()
        r = gt.evaluate_case(beams, gas, world, stability_given=args.stability_given)
        r.update(
            case=k,
            policy="curtain",
            rate_g_s=gas.sources[0].rate_g_s,
            wind_mps=gas.wind.speed_mps,
            stability=gas.wind.stability,
            seconds=time.perf_counter() - t0,
        )
        rows.append(r)
        line = json.dumps({kk: (round(v, 4) if isinstance(v, float) else v) for kk, v in r.items()})
        print(line, flush=True)
        if args.out:
            with args.out.open("a") as f:
                f.write(line + "\n")
    gt.print_table(rows, ["curtain"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
