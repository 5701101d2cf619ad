"""How far a flight's live gas features are from what the env would have shown the policy.

    .venv/bin/python benchmarks/live_gas_features.py RUN [--policy P] [--gas PLUME.toml] [--json]

RUN is a `lfscan fly --gas` run of a gas-observing policy (events.jsonl `gas_features`, beams.csv).
Per decision it compares the features the policy saw (logged) with:

- `env`: what the training env computes from the same flight's steps: one beam per step between
  the pair's voxel centres after the step (the step record's voxels), the env's own plume model
  (`gas/envplume.py`: steady, noise-free), blocked lines 0; "last" is the previous step's beam, the
  largest excess and the block map fold in one beam per step; the first decision sees nothing yet;
- `clean`: the flight's own beams (same rows, same positions and times, the flight's turbulent
  plume) without the sensor's noise, through the flight's feature definition (`replay_features`):
  logged - clean is the sensor noise alone.

Printed per feature group (last beam, largest excess, block map): mean and largest |difference|, and
the block map's mean where the env's block is still 0 (no beam of the plume there: only noise can
lift it). Replays with the code of this tree, so an old run's beams can be re-scored with new
feature definitions (`--replay`: the features this tree's LiveGasFeatures makes from the run's rows
instead of the logged ones).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def env_reference(world, env_config, plume, wind, step_pairs, decision_steps, frame_rows):
    """(D, F) the env's features at each decision from the steps' voxel pairs (the env's plume model)."""
    from lfscan_cli.gas.config import EpisodePlumeConfig
    from lfscan_cli.gas.envplume import SRC_FIELDS, WIND_FIELDS, EnvPlume
    from lfscan_cli.gas.live import LiveGasFeatures, block_index, write_gas_features
    from lfscan_cli.gas.raytrace import line_of_sight_clear

    steady = dataclasses.replace(plume, episode=EpisodePlumeConfig())
    ep = EnvPlume(steady, [world], env_config)
    src = np.zeros((1, ep.num_sources, SRC_FIELDS))
    wrow = np.zeros((1, WIND_FIELDS))
    ep.fill(np.array([0]), np.array([0]), np.zeros((1, 7)), src, wrow)
    lv = np.array([p[0] for p in step_pairs], dtype=np.int64).reshape(-1, 3)
    fv = np.array([p[1] for p in step_pairs], dtype=np.int64).reshape(-1, 3)
    m = len(lv)
    excess = np.zeros(m)
    if m:
        clear = line_of_sight_clear(world.occupied, world.voxel_m, (lv + 0.5) * world.voxel_m,
                                    (fv + 0.5) * world.voxel_m)  # fmt: skip
        ex = ep.excess_ppm_m(np.repeat(src, m, 0), np.repeat(wrow, m, 0), lv, fv)
        excess = np.where(clear, ex, 0.0)
    live = LiveGasFeatures(Path("beams.csv"), world, env_config, wind)
    blocks = block_index(lv, world.shape, live.blocks) if m else np.zeros(0, dtype=np.int64)
    out = np.zeros((len(decision_steps), live.count), dtype=np.float32)
    for i, s in enumerate(decision_steps):
        bm = np.zeros(live.blocks[0] * live.blocks[1])
        if s > 0:
            np.maximum.at(bm, blocks[:s], excess[:s])
        last = excess[s - 1] if s > 0 else 0.0
        best = float(excess[:s].max()) if s > 0 else 0.0
        write_gas_features(out[i : i + 1], live.downwind_ne[None], np.array([live.speed_mps]),
                           np.array([last]), np.array([best]), bm[None],
                           None if frame_rows is None else frame_rows[i : i + 1])  # fmt: skip
    return out


def groups(n_blocks: int) -> dict[str, slice]:
    return {"last": slice(3, 4), "max": slice(4, 5), "blocks": slice(5, 5 + n_blocks)}


def compare(a: np.ndarray, b: np.ndarray, n_blocks: int) -> dict[str, float]:
    out = {}
    for name, sl in groups(n_blocks).items():
        d = np.abs(a[:, sl].astype(np.float64) - b[:, sl])
        out[f"{name}_mean_abs"] = float(d.mean())
        out[f"{name}_max_abs"] = float(d.max())
    return out


def main(argv=None) -> int:
    from lfscan_cli.flight.request import FlyRequest
    from lfscan_cli.flight.runlog import read_events
    from lfscan_cli.gas.beams import BeamSimulator
    from lfscan_cli.gas.beamsfile import Beams, read_beams
    from lfscan_cli.gas.config import load_gas_config
    from lfscan_cli.gas.live import GAS_OBS_FIXED, replay_features
    from lfscan_cli.gas.plume import Plume
    from lfscan_cli.world import load_world

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--policy", type=Path, default=None, help="default: the run's summary 'policy'")
    ap.add_argument("--gas", type=Path, default=None, help="default: the run's summary gas.plume")
    ap.add_argument("--world", type=Path, default=None, help="default: regenerate from the run's env seed")
    ap.add_argument("--replay", choices=("logged", "new", "old"), default="logged",
                    help="score the logged features, this tree's from the run's rows (new), or the "
                    "previous definition's (old: the newest beam as 'last', no noise gate)")  # fmt: skip
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    summary = json.loads((a.run / "summary.json").read_text())
    plume = load_gas_config(a.gas or Path(summary["gas"]["plume"]))
    who = str(a.policy or summary["policy"])
    if who.startswith("baseline:"):
        req = FlyRequest(sitl=True, baseline=who.split(":", 1)[1])
    else:
        req = FlyRequest(sitl=True, policy=Path(who))
    _, env_config, _ = req._policy_and_env({}, plume)
    if a.world is not None:
        world = load_world(a.world)
    else:
        from lfscan_cli.world import generate_world

        world = generate_world(env_config.world, int(summary.get("world_seed") or 0))
    ev = read_events(a.run / "events.jsonl")
    dec = [e for e in ev if e["kind"] == "gas_features"]
    steps = [e for e in ev if e["kind"] == "step"]
    logged = np.array([e["features"] for e in dec], dtype=np.float32)
    counts = [int(e["beams_read"]) for e in dec]
    lvs = [e.get("leader_vox") for e in dec]
    frame = env_config.gas is not None and env_config.gas.observe_frame
    carried = int(summary["gas"].get("beams_carried") or 0)
    beams = read_beams(a.run)
    n_blocks = logged.shape[1] - GAS_OBS_FIXED - (3 if frame else 0)
    wind = plume.wind
    # The pair's voxels at each decision: logged since the step's beam; an older run's from the step
    # before (its voxels after arriving), the first decision's follower unknown.
    after = {int(s["step"]): s for s in steps}
    if all("follower_vox" in e for e in dec):
        fvs = [e["follower_vox"] for e in dec]
    else:
        lvs = [e.get("leader_vox") or (after[int(e["step"]) - 1]["leader_vox"] if int(e["step"]) else None)
               for e in dec]  # fmt: skip
        fvs = [after[int(e["step"]) - 1]["follower_vox"] if int(e["step"]) > 0 else None for e in dec]
    sensor = plume.sensor
    if a.replay == "new":
        logged = replay_features(beams, world, env_config, wind, counts, carried=carried, leader_vox=lvs,
                                 follower_vox=fvs, sensor=sensor)  # fmt: skip
    elif a.replay == "old":
        # No follower voxel: the step's beam is the newest beam; no sensor: no gate; a decision before
        # the first, at no rows: the take-off's beams are in the first decision's features.
        logged = replay_features(beams, world, env_config, wind, [carried, *counts], carried=carried,
                                 leader_vox=[lvs[0], *lvs])[1:]  # fmt: skip
    frame_rows = logged[:, -3:] if frame else None
    ref = env_reference(world, env_config, plume, wind,
                        [(s["leader_vox"], s["follower_vox"]) for s in steps],
                        [int(e["step"]) for e in dec], frame_rows)  # fmt: skip
    # The same rows without the sensor's noise (the flight's plume, turbulence and all).
    sim = BeamSimulator(Plume(plume, world), world)
    la, fo = beams.local_m(world)
    true = sim.true_ppm_m(beams.t_unix_s, la, fo)
    clean_beams = Beams(beams.t_unix_s, beams.leader_lla, beams.follower_lla, true)
    clean = replay_features(clean_beams, world, env_config, wind, counts, carried=carried, leader_vox=lvs,
                            follower_vox=fvs)  # fmt: skip
    bl = groups(n_blocks)["blocks"]
    zero = ref[:, bl] == 0
    # Blocks the flight has measured in (a beam with the leader there): where noise can show.
    visited = np.zeros_like(zero)
    if len(beams):
        from lfscan_cli.gas.live import block_index

        la0, _ = beams.local_m(world)
        bi = block_index(np.floor(la0 / world.voxel_m).astype(np.int64), world.shape,
                         (int(round(np.sqrt(n_blocks))),) * 2)  # fmt: skip
        for i, n in enumerate(counts):
            visited[i, np.unique(bi[:n])] = True
    vz = zero & visited
    res = {
        "run": str(a.run),
        "decisions": len(dec),
        "beams": len(beams),
        "features": {
            "logged": "logged in flight",
            "new": "replayed, this tree's definition",
            "old": "replayed, the newest beam and no noise gate",
        }[a.replay],  # fmt: skip
        "vs_env": compare(logged, ref, n_blocks),
        "noise_only": compare(logged, clean, n_blocks),
        "blocks_where_env_is_0_mean": float(logged[:, bl][zero].mean()) if zero.any() else 0.0,
        "blocks_where_env_is_0_clean_mean": float(clean[:, bl][zero].mean()) if zero.any() else 0.0,
        "env_blocks_nonzero_frac": float((~zero).mean()),
        "visited_blocks_where_env_is_0_mean": float(logged[:, bl][vz].mean()) if vz.any() else 0.0,
        "visited_blocks_where_env_is_0_clean_mean": float(clean[:, bl][vz].mean()) if vz.any() else 0.0,
    }
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        for k, v in res.items():
            if isinstance(v, dict):
                print(k + ": " + ", ".join(f"{kk} {vv:.6f}" for kk, vv in v.items()))
            else:
                print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
