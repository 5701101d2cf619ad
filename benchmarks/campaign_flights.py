"""Wall-clock mission time to a coverage fraction, measured from real-time campaign flights.

`run`: fly one campaign on the embedded simulator, sortie after sortie, each one a separate
`lfscan fly --sitl [--pairs K] --continue PREVIOUS` process (so the turnaround between sorties is
what it really is: landing, disarm, the process ending, the next one starting its simulator,
connecting, pre-flight checks, arming, take-off), until the campaign's measured map reaches
`--until` of the free volume or `--max-sorties` were flown.

`analyse`: from the run folders' events.jsonl (UNIX times stamped as the flight went), the time from
the first take-off command of sortie 1 to the first mission step whose campaign coverage (the shared
map, carried over) reached the fraction; and the calibration numbers: seconds per mission step
(mission_start -> mission_end over the steps flown) and the per-sortie overhead (wall clock of a
sortie that is not mission steps: take-off, return and landing, and the turnaround to the next
take-off).

`estimate`: those numbers applied to the campaigns `lfscan eval --sorties S --pairs K` flies in the
environment (the same library call, `rl.campaign.evaluate_campaign`, on its held-out worlds of the
shipped world size): per world, T = first climb + mission steps to the target x seconds per step +
(sorties to the target - 1) x the cycle overhead.

    .venv/bin/python benchmarks/campaign_flights.py run --pairs 2 --out /tmp/camp/k2 -- \\
        --baseline greedy --config small.toml --seed 3 --max-steps 1000
    .venv/bin/python benchmarks/campaign_flights.py analyse /tmp/camp/k1 /tmp/camp/k2 /tmp/camp/k4 --json
    .venv/bin/python benchmarks/campaign_flights.py estimate /tmp/camp/k1 /tmp/camp/k2 /tmp/camp/k4
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

LFSCAN = str(Path(sys.executable).with_name("lfscan"))


def run(args: argparse.Namespace, extra: list[str]) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prev: Path | None = None
    for k in range(1, args.max_sorties + 1):
        run_dir = out / f"sortie-{k}"
        if (run_dir / "summary.json").exists():  # resume a campaign driver that was stopped
            prev = run_dir
            cov = json.loads((run_dir / "summary.json").read_text()).get("coverage", 0.0)
            if cov >= args.until:
                return 0
            continue
        cmd = [LFSCAN, "fly", "--sitl", "--out", str(run_dir), "--json", *extra]
        if args.pairs > 1:
            cmd += ["--pairs", str(args.pairs)]
        if prev is not None:
            cmd += ["--continue", str(prev)]
        t0 = time.time()
        with (out / f"sortie-{k}.stderr").open("w") as err:
            p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True, check=False)
        (out / f"sortie-{k}.json").write_text(p.stdout)
        try:
            cov = float(json.loads(p.stdout)["coverage"])
        except (ValueError, KeyError):
            print(
                f"sortie {k}: exit {p.returncode}, no summary (see {out}/sortie-{k}.stderr)", file=sys.stderr
            )
            return 1
        print(f"sortie {k}: exit {p.returncode}, {time.time() - t0:.0f} s, campaign coverage {cov:.3f}")
        if p.returncode != 0:
            return p.returncode
        prev = run_dir
        if cov >= args.until:
            return 0
    return 0


def _events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.strip()]


def analyse_campaign(folder: Path, fractions: tuple[float, ...] = (0.25, 0.5)) -> dict:
    """One campaign's timings (see the module docstring)."""
    sorties = sorted(
        (p for p in folder.glob("sortie-*") if p.is_dir()), key=lambda p: int(p.name.split("-")[1])
    )
    rows = []
    for s in sorties:
        ev = _events(s)
        summ = json.loads((s / "summary.json").read_text())
        takeoffs = [e["t_unix_s"] for e in ev if e["kind"] == "takeoff"]
        steps = [e for e in ev if e["kind"] == "step"]
        starts = [e["t_unix_s"] for e in ev if e["kind"] == "mission_start"]
        ends = [e["t_unix_s"] for e in ev if e["kind"] == "mission_end"]
        landed = [e["t_unix_s"] for e in ev if e["kind"] == "landed"]
        rows.append(
            {
                "run_dir": str(s),
                "pairs": int(summ.get("pairs") or 1),
                "first_event_unix_s": ev[0]["t_unix_s"],
                "takeoff_unix_s": min(takeoffs),
                "mission_start_unix_s": min(starts),
                "mission_end_unix_s": max(ends),
                "last_landed_unix_s": max(landed) if landed else None,
                "last_event_unix_s": ev[-1]["t_unix_s"],
                "steps": len(steps),
                "steps_per_pair": len(steps) / int(summ.get("pairs") or 1),
                "coverage": float(summ["coverage"]),
                "step_times": [(e["t_unix_s"], float(e["coverage"])) for e in steps],
                "landed": bool(summ.get("landed")),
                "world_digest": summ.get("world_digest"),
                "world": summ.get("world"),
            }
        )
    t0 = rows[0]["takeoff_unix_s"]
    reached: dict[str, dict | None] = {}
    for f in fractions:
        hit = None
        for i, r in enumerate(rows):
            for t, c in r["step_times"]:
                if c >= f:
                    hit = {"wall_s": t - t0, "sortie": i + 1, "coverage": c}
                    break
            if hit:
                break
        reached[f"{round(f * 100)}%"] = hit
    mission_s = sum(r["mission_end_unix_s"] - r["mission_start_unix_s"] for r in rows)
    step_s_per_pair = mission_s / max(1.0, sum(r["steps_per_pair"] for r in rows))
    # Per-sortie overhead: everything of a sortie's cycle that is not mission steps, from its take-off
    # to the next sortie's take-off (the last sortie: to its last landing).
    overheads = []
    for i, r in enumerate(rows):
        nxt = rows[i + 1]["takeoff_unix_s"] if i + 1 < len(rows) else r["last_landed_unix_s"]
        if nxt is None:
            continue
        overheads.append((nxt - r["takeoff_unix_s"]) - (r["mission_end_unix_s"] - r["mission_start_unix_s"]))
    turnarounds = [
        rows[i + 1]["takeoff_unix_s"] - rows[i]["last_landed_unix_s"]
        for i in range(len(rows) - 1)
        if rows[i]["last_landed_unix_s"] is not None
    ]
    return {
        "folder": str(folder),
        "pairs": rows[0]["pairs"],
        "sorties": len(rows),
        "final_coverage": rows[-1]["coverage"],
        "reached": reached,
        "mission_steps_per_pair": [r["steps_per_pair"] for r in rows],
        "seconds_per_step": step_s_per_pair,
        "overhead_s_per_sortie": overheads,
        "turnaround_s": turnarounds,
        "all_landed": all(r["landed"] for r in rows),
        "climb_s": rows[0]["mission_start_unix_s"] - rows[0]["takeoff_unix_s"],
        "world": rows[0]["world"],
        "world_digest": rows[0]["world_digest"],
        "sortie_wall_s": [
            (r["last_landed_unix_s"] or r["last_event_unix_s"]) - r["takeoff_unix_s"] for r in rows
        ],
    }


def analyse(args: argparse.Namespace) -> int:
    res = [analyse_campaign(Path(f)) for f in args.folders]
    for r in res:  # against the one-pair campaign on the same world
        base = next((x for x in res if x["pairs"] == 1 and x["world_digest"] == r["world_digest"]), None)
        h = r["reached"].get("50%")
        b = base["reached"].get("50%") if base else None
        r["ratio_to_one_pair_50%"] = (h["wall_s"] / b["wall_s"]) if (h and b) else None
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for r in res:
        h = r["reached"].get("50%")
        print(
            f"{r['world']}, K={r['pairs']}: {r['sorties']} sorties, final {r['final_coverage']:.3f}; 50 % at "
            + (f"{h['wall_s']:.0f} s (sortie {h['sortie']})" if h else "not reached")
            + f"; ratio {r['ratio_to_one_pair_50%']}; {r['seconds_per_step']:.2f} s/step; overhead "
            f"{[round(x) for x in r['overhead_s_per_sortie']]} s; turnaround {[round(x) for x in r['turnaround_s']]} s"
        )
    return 0


def calibration(results: list[dict]) -> dict[int, dict]:
    """Per K: seconds per mission step, the full cycle overhead of a sortie (take-off to the next
    take-off, less the mission steps) and the first climb (take-off -> mission start), pooled over
    the campaigns flown with that K (means)."""
    out: dict[int, dict] = {}
    for k in sorted({r["pairs"] for r in results}):
        rs = [r for r in results if r["pairs"] == k]
        cycles = [o for r in rs for o in r["overhead_s_per_sortie"][: max(0, r["sorties"] - 1)]]
        out[k] = {
            "seconds_per_step": sum(r["seconds_per_step"] for r in rs) / len(rs),
            "cycle_overhead_s": sum(cycles) / len(cycles) if cycles else None,
            "climb_s": sum(r["climb_s"] for r in rs) / len(rs),
            "campaigns": len(rs),
        }
    pooled = [c["cycle_overhead_s"] for c in out.values() if c["cycle_overhead_s"] is not None]
    for c in out.values():  # a K whose campaigns all ended within sortie 1 borrows the others' overhead
        if c["cycle_overhead_s"] is None and pooled:
            c["cycle_overhead_s"] = sum(pooled) / len(pooled)
            c["cycle_overhead_from"] = "the other K (no second sortie flown)"
    return out


def estimate(args: argparse.Namespace) -> int:
    """The flights' calibration applied to `lfscan eval --sorties S --pairs K` campaigns (the library call
    the command makes): per held-out world, T(target) = first climb + mission steps to the target x
    seconds per step + (sorties to the target - 1) x the cycle overhead."""
    import numpy as np

    from lfscan_cli.rl.campaign import evaluate_campaign
    from lfscan_cli.rl.policy import load_policy, make_baseline

    cal = calibration([analyse_campaign(Path(f)) for f in args.folders])
    rows = []
    for name in args.policies:
        for k in args.pairs:
            if name.startswith("baseline:"):
                from lfscan_cli.env.config import EnvConfig

                env_cfg = EnvConfig()
                pol = make_baseline(name.split(":", 1)[1], env_cfg, args.seed)
            else:
                pol = load_policy(name)
                env_cfg = pol.env_config
            res = evaluate_campaign(
                pol, env_cfg, sorties=args.sorties, worlds=args.worlds, seed=args.seed, pairs=k
            )
            c = cal[k]
            st, so = res.steps_to[args.target], res.sorties_to(args.target)
            ok = (st >= 0) & (so > 0)
            t = c["climb_s"] + st * c["seconds_per_step"] + (so - 1) * c["cycle_overhead_s"]
            tt = np.where(ok, t, np.inf)
            rows.append(
                {
                    "policy": name,
                    "pairs": k,
                    "reached": int(ok.sum()),
                    "of": args.worlds,
                    "median_s": float(np.median(tt)),
                    "mean_s_reached": float(t[ok].mean()) if ok.any() else None,
                    "median_steps": float(np.median(np.where(ok, st, np.inf))),
                    "median_sorties": float(np.median(np.where(ok, so, np.inf))),
                    "calibration": c,
                }
            )
    base = {r["policy"]: r["median_s"] for r in rows if r["pairs"] == 1}
    for r in rows:
        b = base.get(r["policy"])
        r["ratio_to_one_pair"] = (
            r["median_s"] / b if b and np.isfinite(b) and np.isfinite(r["median_s"]) else None
        )
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(
                f"{r['policy']} K={r['pairs']}: median {r['median_s']:.0f} s ({r['median_s'] / 60:.1f} min; {r['median_sorties']} sorties, "
                f"{r['median_steps']} steps), reached {r['reached']}/{r['of']}, ratio {r['ratio_to_one_pair']}"
            )
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--pairs", type=int, default=1)
    r.add_argument("--out", required=True)
    r.add_argument("--until", type=float, default=0.5)
    r.add_argument("--max-sorties", type=int, default=8)
    a = sub.add_parser("analyse")
    a.add_argument("folders", nargs="+")
    a.add_argument("--json", action="store_true")
    e = sub.add_parser("estimate")
    e.add_argument("folders", nargs="+", help="campaign folders flown (the calibration)")
    e.add_argument("--policies", nargs="+", default=["policies/default", "baseline:greedy"])
    e.add_argument("--pairs", type=int, nargs="+", default=[1, 2, 4])
    e.add_argument("--sorties", type=int, default=12)
    e.add_argument("--worlds", type=int, default=20)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--target", type=float, default=0.5)
    e.add_argument("--json", action="store_true")
    argv = sys.argv[1:]
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1 :]
    args = ap.parse_args(argv)
    if args.cmd == "run":
        return run(args, extra)
    return analyse(args) if args.cmd == "analyse" else estimate(args)


if __name__ == "__main__":
    raise SystemExit(main())
