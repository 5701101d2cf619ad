"""Does a policy's campaign cross the plume? The fast proxy of gas_targets.py's "crossed" column.

    .venv/bin/python benchmarks/plume_crossing.py [--first-case 1000] [--cases 24] [--sorties 2]
        [--policies plume2,plume,lawnmower] [--per-case] [--survey FILE]

The same cases and campaigns as benchmarks/gas_targets.py (its `make_case`, `fly_campaign`, the
sensor's rate along every step; sequential sorties unless `--parallel-sorties`), without the
reconstruction and the inversion (seconds per case instead of a minute). A campaign crosses the plume
when one of its beams reads at least `--threshold` ppm*m (default 6) above the background in the
case's meandering, puffing plume (noise-free: gas_targets.py's reconstruction needs a beam about 5
ppm*m above the noise). Printed per policy, one JSON line: plumes crossed, beams above the threshold
per campaign (median), the leader's median height above the ground (voxels, over all beams of a
campaign; median over the cases) and the largest excess per campaign (median). Validation cases are
1000 and up (the held-out ones, 0-23, are for the final table only).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import gas_targets as gt  # noqa: E402


def campaign_crossing(
    name: str, env_config, k: int, *, sorties: int, parallel: bool, threshold: float, survey=None
):
    """(beams above threshold, median leader height above ground in voxels, largest excess) of case k."""
    from lfscan_cli.gas.plume import Plume
    from lfscan_cli.world.grid import generate_world

    world = generate_world(env_config.world, int(1e9) + k)
    gas = gt.make_case(k, world)
    pol = gt.load_policy_by_name(name, env_config, gas, parallel=parallel, survey=survey)
    t, lead, fol = gt.fly_campaign(
        pol,
        gt.campaign_env_config(pol, env_config, gas),
        world,
        sorties=sorties,
        seed=k,
        speed_mps=4.0,
        rate_hz=5.0,
        t0=1.7e9 + k * 1e5,
        parallel=parallel,
    )
    if not len(t):
        return 0, 0.0, 0.0
    vm = world.voxel_m
    ground = world.ground_top_vox()
    i = np.clip((lead[:, 0] // vm).astype(int), 0, world.shape[0] - 1)
    j = np.clip((lead[:, 1] // vm).astype(int), 0, world.shape[1] - 1)
    agl = float(np.median(lead[:, 2] / vm - 0.5 - ground[i, j]))
    y, ok = gt.BeamSimulator(Plume(gas, world), world).measure(t, lead, fol)
    excess = y[ok] - gas.background_ppm * np.linalg.norm(fol - lead, axis=1)[ok]
    return int((excess >= threshold).sum()), agl, float(excess.max()) if len(excess) else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--first-case", type=int, default=1000)
    ap.add_argument("--cases", type=int, default=24)
    ap.add_argument("--sorties", type=int, default=2)
    ap.add_argument("--policies", default="plume2,plume,lawnmower")
    ap.add_argument("--threshold", type=float, default=6.0, help="beam excess that crosses, ppm*m")
    ap.add_argument("--parallel-sorties", action="store_true", help="the campaigns before session 4")
    ap.add_argument("--survey", type=Path, default=None, help="plume-survey's [survey] table from this TOML")
    ap.add_argument("--per-case", action="store_true", help="also one JSON line per case (beams above)")
    args = ap.parse_args()

    from lfscan_cli.rl.policy import load_policy

    env_config = load_policy(gt.REPO / "policies" / "default").env_config
    survey = None
    if args.survey is not None:
        from lfscan_cli.rl.survey_config import load_survey_file

        survey = load_survey_file(args.survey)
    for name in args.policies.split(","):
        t0 = time.perf_counter()
        per = [
            campaign_crossing(
                name,
                env_config,
                k,
                sorties=args.sorties,
                parallel=args.parallel_sorties,
                threshold=args.threshold,
                survey=survey,
            )
            for k in range(args.first_case, args.first_case + args.cases)
        ]
        n, agl, mx = (np.array(v) for v in zip(*per, strict=True))
        if args.per_case:
            for k, (nk, ak, mk) in enumerate(per, start=args.first_case):
                print(
                    json.dumps({"policy": name, "case": k, "beams_above": nk, "agl_vox": ak, "max_ppm_m": mk})
                )
        row = {
            "policy": name,
            "first_case": args.first_case,
            "cases": args.cases,
            "sorties": args.sorties,
            "crossed": int((n > 0).sum()),
            "beams_above_median": float(np.median(n)),
            "leader_agl_vox_median": float(np.median(agl)),
            "largest_excess_ppm_m_median": round(float(np.median(mx)), 1),
            "seconds": round(time.perf_counter() - t0, 1),
        }
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
