"""The slow, obviously right version of SwarmScanEnv's step: Python loops over worlds, pairs and voxels.

For tests only (`tests/env/test_swarm.py` runs both side by side on random actions). No randomness:
it starts from the worlds, launches and measured maps the fast env drew, and never auto-resets.
Same rules as the fast env's docstring, written out one pair at a time.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env.actions import ACTION_BEARING_STEP, ACTION_DELTA_VOX, ORBIT_CCW, ORBIT_CW, RETURN
from lfscan_cli.env.battery import rtl_cost_frac, step_drain_frac
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.env.observation import build_observation
from lfscan_cli.env.state import ScanState
from lfscan_cli.env.tables import make_tables
from lfscan_cli.world.geometry import NUM_BEARINGS


class SwarmReference:
    """N worlds (boolean occupancy) x K pairs, one step at a time, in plain Python."""

    def __init__(
        self, config: EnvConfig, occupied: np.ndarray, launch: np.ndarray, measured: np.ndarray
    ) -> None:
        self.cfg = config
        self.t = make_tables(config)
        self.occ = np.asarray(occupied, dtype=bool)  # (N, X, Y, Z)
        self.meas = np.asarray(measured, dtype=bool) & ~self.occ
        n, k = launch.shape[:2]
        self.n, self.k = n, k
        self.leader = [[np.array(launch[i, p, :3]) for p in range(k)] for i in range(n)]
        self.home = [[v.copy() for v in row] for row in self.leader]
        self.bearing = [[int(launch[i, p, 3]) % NUM_BEARINGS for p in range(k)] for i in range(n)]
        self.battery = [
            [np.array(config.battery_start_frac, dtype=np.float32) for _ in range(k)] for _ in range(n)
        ]
        self.steps = [[0] * k for _ in range(n)]
        self.live = [[True] * k for _ in range(n)]
        for i in range(n):
            for p in range(k):
                self._beam(i, p)

    def follower(self, i: int, p: int) -> np.ndarray:
        return self.leader[i][p] + self.t.formation[self.bearing[i][p]]

    def _free(self, i: int, v: np.ndarray) -> bool:
        return bool(np.all(v >= 0) and np.all(v < self.occ.shape[1:]) and not self.occ[i][tuple(v)])

    def _outside(self, v: np.ndarray) -> bool:
        return not (np.all(v >= 0) and np.all(v < self.occ.shape[1:]))

    def _beam(self, i: int, p: int) -> int:
        """Measure pair p's beam in world i; the number of voxels it measured first."""
        b = self.bearing[i][p]
        pts = [
            self.leader[i][p] + o
            for o, ok in zip(self.t.line_offsets[b], self.t.line_valid[b], strict=True)
            if ok
        ]
        if not all(self._free(i, v) for v in pts):
            return 0
        new = 0
        for v in pts:
            if not self.meas[i][tuple(v)]:
                self.meas[i][tuple(v)] = True
                new += 1
        return new

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actions (N * K,); returns reward, terminated, truncated (N * K,)."""
        cfg, t = self.cfg, self.t
        n, k = self.n, self.k
        rew = np.zeros(n * k, dtype=np.float32)
        term = np.zeros(n * k, dtype=bool)
        trunc = np.zeros(n * k, dtype=bool)
        s2 = cfg.separation_vox**2
        for i in range(n):
            outcome = {}
            for p in range(k):
                if not self.live[i][p]:
                    continue
                a = int(actions[i * k + p])
                lead, foll = self.leader[i][p], self.follower(i, p)
                coll = bound = 0
                ok = False
                if a < 6:
                    d = ACTION_DELTA_VOX[a]
                    for v in (lead + d, foll + d):
                        if self._outside(v):
                            bound += 1
                        elif self.occ[i][tuple(v)]:
                            coll += 1
                    ok = coll == 0 and bound == 0
                elif a in (ORBIT_CW, ORBIT_CCW):
                    arc = [lead + o for o in t.arc_offsets[self.bearing[i][p], 0 if a == ORBIT_CW else 1]]
                    if any(self._outside(v) for v in arc):
                        bound = 1
                    elif any(self.occ[i][tuple(v)] for v in arc):
                        coll = 1
                    ok = coll == 0 and bound == 0
                new_l = lead + ACTION_DELTA_VOX[a] * ok
                new_b = (self.bearing[i][p] + ACTION_BEARING_STEP[a] * ok) % NUM_BEARINGS
                outcome[p] = dict(a=a, ok=ok, coll=coll, bound=bound, new=[new_l, new_l + t.formation[new_b]])
            # Separation, against every other pair still flying (not returning): now and where it goes.
            for p, o in outcome.items():
                o["sep"] = False
                if not o["ok"]:
                    continue
                for q in range(k):
                    if q == p or not self.live[i][q] or outcome.get(q, {}).get("a") == RETURN:
                        continue
                    others = [self.leader[i][q], self.follower(i, q)] + outcome[q]["new"]
                    if any(int(((u - w) ** 2).sum()) < s2 for u in o["new"] for w in others):
                        o["sep"] = True
                        o["ok"] = False
            for p in sorted(outcome):  # in pair order: a voxel two pairs measure goes to the first
                o = outcome[p]
                a, ok = o["a"], o["ok"]
                rtl_before = rtl_cost_frac(self.leader[i][p][None], self.home[i][p][None], cfg)
                drain = step_drain_frac(
                    cfg, np.array([a]), np.array([ok]), np.array([self.bearing[i][p]]), rtl_before
                )[0]
                if a == RETURN:
                    self.leader[i][p] = self.home[i][p].copy()
                elif ok:
                    self.leader[i][p] = self.leader[i][p] + ACTION_DELTA_VOX[a]
                    self.bearing[i][p] = (self.bearing[i][p] + ACTION_BEARING_STEP[a]) % NUM_BEARINGS
                self.battery[i][p] = self.battery[i][p] - drain.astype(np.float32)
                o["drain"] = drain
            for p in sorted(outcome):
                outcome[p]["new_vox"] = 0 if outcome[p]["a"] == RETURN else self._beam(i, p)
            for p in sorted(outcome):
                o = outcome[p]
                a = o["a"]
                need = (
                    rtl_cost_frac(self.leader[i][p][None], self.home[i][p][None], cfg)[0]
                    + cfg.battery_reserve_frac
                )
                if a == RETURN:
                    need[:] = 0.0
                n_dep = int((self.battery[i][p] < need).sum())
                self.battery[i][p] = np.maximum(self.battery[i][p], np.float32(0.0))
                r = (
                    cfg.r_scan * o["new_vox"]
                    - cfg.r_collision * o["coll"]
                    - cfg.r_boundary * o["bound"]
                    - cfg.r_battery * n_dep
                    - cfg.r_energy * (o["drain"][0] + o["drain"][1])
                    + cfg.r_return * (a == RETURN and n_dep == 0)
                    - cfg.r_separation * o["sep"]
                )
                self.steps[i][p] += 1
                row = i * k + p
                rew[row] = r
                term[row] = a == RETURN or n_dep > 0
                trunc[row] = not term[row] and self.steps[i][p] >= cfg.max_steps
                if term[row] or trunc[row]:
                    self.live[i][p] = False
        return rew, term, trunc

    def observation(self, i: int, p: int) -> dict[str, np.ndarray]:
        """Observation of pair p of world i: build_observation's channels and vec, plus other pairs."""
        cfg = self.cfg
        lead = self.leader[i][p]
        st = ScanState(
            occupied=self.occ[i][None],
            measured=self.meas[i][None],
            leader_vox=lead[None].astype(np.int64),
            follower_vox=self.follower(i, p)[None].astype(np.int64),
            bearing_idx=np.array([self.bearing[i][p]], dtype=np.int64),
            home_vox=self.home[i][p][None].astype(np.int64),
            battery_frac=self.battery[i][p][None],
            step_idx=np.array([self.steps[i][p]], dtype=np.int64),
            spacing_vox=cfg.spacing_vox,
        )
        ob = build_observation(st, cfg)
        w = cfg.window_vox
        others = np.zeros((1, w, w, w), dtype=np.uint8)
        for q in range(self.k):
            if q == p or not self.live[i][q]:
                continue
            for v in (self.leader[i][q], self.follower(i, q)):
                rel = v - lead + w // 2
                if np.all(rel >= 0) and np.all(rel < w):
                    others[0, rel[0], rel[1], rel[2]] = 1
        return {"map": np.concatenate([ob["map"][0], others]), "vec": ob["vec"][0]}
