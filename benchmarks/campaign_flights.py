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

    .venv/bin/python benchmarks/campaign_flights.py run --pairs 2 --out /tmp/camp/k2 -- \\
        --baseline greedy --config small.toml --seed 3 --max-steps 1000
    .venv/bin/python benchmarks/campaign_flights.py analyse /tmp/camp/k1 /tmp/camp/k2 /tmp/camp/k4 --json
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
        "sortie_wall_s": [
            (r["last_landed_unix_s"] or r["last_event_unix_s"]) - r["takeoff_unix_s"] for r in rows
        ],
    }


def analyse(args: argparse.Namespace) -> int:
    res = [analyse_campaign(Path(f)) for f in args.folders]
    base = next((r for r in res if r["pairs"] == 1), None)
    for r in res:
        h = r["reached"].get("50%")
        b = base["reached"].get("50%") if base else None
        r["ratio_to_one_pair_50%"] = (h["wall_s"] / b["wall_s"]) if (h and b) else None
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    for r in res:
        h = r["reached"].get("50%")
        print(
            f"K={r['pairs']}: {r['sorties']} sorties, final {r['final_coverage']:.3f}; 50 % at "
            + (f"{h['wall_s']:.0f} s (sortie {h['sortie']})" if h else "not reached")
            + f"; ratio {r['ratio_to_one_pair_50%']}; {r['seconds_per_step']:.2f} s/step; overhead "
            f"{[round(x) for x in r['overhead_s_per_sortie']]} s; turnaround {[round(x) for x in r['turnaround_s']]} s"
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
    argv = sys.argv[1:]
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1 :]
    args = ap.parse_args(argv)
    return run(args, extra) if args.cmd == "run" else analyse(args)


if __name__ == "__main__":
    raise SystemExit(main())
