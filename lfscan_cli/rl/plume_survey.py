"""A wind-aware plume survey: stacked crosswind transects downwind of the expected release.

The way a mass-balance operator flies (Fosco et al., Methane 2025: stacked crosswind transects
downwind of a controlled release). The policy knows what a user knows: the mean wind (speed and the
direction it blows FROM, as a met station reads it) and roughly where the release is (the suspected
release area of its `SurveyConfig`, the `[survey]` table of rl/survey_config.py: a box in the world's
metres or in lat/lon; by default the envelope of benchmarks/gas_targets.py's cases, 0.25-0.4 world
widths upwind of the world's centre and 0.15 widths across the wind). It never sees the source.

Plan (per pair, made at the first step of a sortie from the world, the wind and the measured map):
- Planes perpendicular to the wind at `planes_m` metres downwind of the area's centre (default 9, from
  4 m upwind to 76 m downwind of it: 8 m apart near the release, 12 m farther on). A ground release in stable air (class E), or a weak
  one in a fast wind, shows only within a few tens of metres of it before its plume (which keeps its
  source's ground altitude) runs into rising ground or falls under the sensor's floor: the near planes
  catch it, whichever part of the area it is in; several distances let the source inversion place the
  release along the wind, the far planes see a wider, taller plume for the mass balance. Once those
  legs are flown (later sorties), the planes between them and one beyond.
- In each plane, a crosswind line (a 4-connected staircase on the grid for an oblique wind) spanning
  the area's crosswind extent and `margin_m` beyond either side, flown at absolute layers: the
  model's plume keeps the altitude of its source's ground, so the layers are the release area's ground levels and up to
  `stack_layers` - 1 above each, lowest first. Where the terrain rises above a layer the pair climbs
  over it (the lowest layer with open sky above both UAVs) and comes back down; a line the terrain
  lifts almost everywhere (less than `min_on_layer_frac` on its layer) is left out.
- The follower flies at the bearing (one of the 8) nearest to the crosswind direction, so every beam
  lies along the transect: a beam is a crosswind line integral, what mass balance sums.
- Legs are flown lowest layer first, zig-zagging between the planes, then the next layer up. A leg most
  of whose voxels are already measured (the campaign's map carried over: `fly --continue`, or the
  env reset with a measured map) is skipped, so each sortie flies the next planes and heights.
- With `[gas] observe`, the wind comes from the observation's gas features (downwind unit vector and
  speed, gas/live.py); otherwise from `env_config.gas.wind`. And the last beam's excess is read: once
  the plume has shown on some layers, the rest of the campaign flies the layers from one below to
  one above those first, on every configured plane (the stack grows while the top layer still reads
  the plume), the layers beyond after them, the planes in between last (an operator stacks
  transects until the plume's top is passed). With the nine default planes this reorders little:
  the test cases read as many plume beams as the blind plan.
  What was read is remembered by the policy object for the campaign (a sortie on a fresh map starts
  afresh); a new object (`lfscan fly --continue` in a new process) has the measured map and, for the
  revisits below, the plume readings of the run's beams.csv (`carry_readings`: the plan's segments
  through them, and their layers as the layers where the plume read).
- Passes again over the plume (with `[gas] observe`): the part of a leg on which the plume read,
  from `repeat_pad_m` before the first reading to as far after the last, is remembered for the
  campaign. Every later sortie starts by flying each of those segments `revisit_passes` times (back
  and forth), then the rest of its plan; `repeat_passes` flies them again right after the leg (off by
  default). The plume is unsteady (meander, puffs), and the emission estimate's error is set by how
  many independent samples of it the beams hold: on dev cases the same flight's beams measured a
  second time at an independent time took the median error from 16.8 % to 9.5 %. Passes right after
  one another are not independent (the meander's time scale is a minute, a puff's tens of seconds at
  low wind) and did not help on fresh dev cases; a later sortie's are minutes apart (README, Gas).
  A segment is part of a planned leg, so it keeps the plan's safety (inside the volume, in free air,
  above the terrain).

Moves are only those `valid_action_mask` allows (blocked: climb); a target not reached within its
distance plus `stall_steps` is skipped. Returns to launch by the baselines' battery rule
(`_return_needed`), or when the plan is done.
"""

from __future__ import annotations

import math

import numpy as np

from lfscan_cli.env import EnvConfig, valid_action_mask
from lfscan_cli.env.actions import DOWN, EAST, NORTH, ORBIT_CCW, ORBIT_CW, RETURN, SOUTH, UP, WEST
from lfscan_cli.env.state import ScanState
from lfscan_cli.errors import ConfigError
from lfscan_cli.rl.baselines import _return_needed
from lfscan_cli.rl.survey_config import SurveyConfig
from lfscan_cli.world.geometry import NUM_BEARINGS, formation_offsets_table


def wind_from_env(env_config: EnvConfig, obs: dict[str, np.ndarray] | None, n: int) -> np.ndarray:
    """(N, 2) downwind unit vector (north, east) per pair: the gas features of `obs` when the config
    observes gas, else `env_config.gas.wind`."""
    from lfscan_cli.env.observation import gas_obs_size, vec_layout
    from lfscan_cli.gas.plume import wind_to_unit

    gas = env_config.gas
    if gas is None:
        raise ConfigError(
            "the plume-survey policy needs the wind: give the env config a [gas] table (its wind is "
            "what a met station reads; the source is not used)"
        )
    g = vec_layout(env_config)["gas"].start
    if gas.observe and obs is not None and gas_obs_size(env_config) and np.shape(obs["vec"])[1] >= g + 2:
        d = np.asarray(obs["vec"][:, g : g + 2], dtype=np.float64)
        norm = np.hypot(d[:, 0], d[:, 1])
        ok = norm > 1e-6
        out = np.zeros((n, 2))
        out[ok] = d[ok] / norm[ok, None]
        if ok.all():
            return out
        fallback = np.array(wind_to_unit(gas.wind.from_deg), dtype=np.float64)
        out[~ok] = fallback
        return out
    wn, we = wind_to_unit(gas.wind.from_deg)
    return np.tile(np.array([float(wn), float(we)]), (n, 1))


def crosswind_bearing(downwind: np.ndarray) -> int:
    """The bearing index (0 = north, clockwise 45 deg steps) nearest to the crosswind direction
    90 deg clockwise of `downwind` (north, east)."""
    cn, ce = -downwind[1], downwind[0]
    ang = math.degrees(math.atan2(ce, cn)) % 360.0
    return int(round(ang / 45.0)) % NUM_BEARINGS


def staircase(p0: np.ndarray, p1: np.ndarray, voxel_m: float) -> np.ndarray:
    """(K, 2) int64: the 4-connected voxel columns (n, e) along the segment p0 -> p1 (metres)."""
    length = float(np.hypot(*(p1 - p0)))
    k = max(int(math.ceil(length / (0.25 * voxel_m))), 1)
    pts = p0[None] + (np.arange(k + 1) / k)[:, None] * (p1 - p0)[None]
    cells = np.floor(pts / voxel_m).astype(np.int64)
    out = [cells[0]]
    for c in cells[1:]:
        last = out[-1]
        if np.array_equal(c, last):
            continue
        if c[0] != last[0] and c[1] != last[1]:
            out.append(np.array([c[0], last[1]]))  # one axis at a time: the pair moves N/S/E/W
        out.append(c)
    return np.array(out, dtype=np.int64)


class PlumeSurveyPolicy:
    """Stacked crosswind transects downwind of the expected release (module docstring)."""

    name = "plume-survey"

    def __init__(
        self,
        env_config: EnvConfig,
        seed: int = 0,
        *,
        survey: SurveyConfig | None = None,
        skip_measured_frac: float = 0.6,
        stall_steps: int = 8,
        min_on_layer_frac: float = 0.1,
        found_ppm_m: float = 5.0,
    ) -> None:
        if env_config.gas is None:
            wind_from_env(env_config, None, 1)  # the one clear error
        self.env_config = env_config
        self.survey = SurveyConfig() if survey is None else survey
        if self.survey.release_lat_deg is not None:
            raise ConfigError(
                "survey.release_lat_deg needs the world's origin: convert the area with "
                "SurveyConfig.in_world(world) before building the policy"
            )
        self.planes_m = tuple(float(s) for s in self.survey.planes_m)
        self.stack_layers = int(self.survey.stack_layers)
        self.skip_measured_frac = float(skip_measured_frac)
        self.stall_steps = int(stall_steps)
        self.min_on_layer_frac = float(min_on_layer_frac)
        self.found_ppm_m = float(found_ppm_m)
        self.offsets = formation_offsets_table(env_config.spacing_vox)
        self.carried_hits: np.ndarray | None = None
        """Readings of the campaign's earlier sorties (`carry_readings`), used at the first plan."""
        self.n = -1
        self.paths: list[np.ndarray] = []
        self.legs: list[list[np.ndarray]] = []
        """Per pair: the legs of its current sortie's plan (each (K, 3) leader voxels, in flight order)."""

    # --- the interface of rl/baselines.py ----------------------------------------------------------

    def reset(self, done_mask: np.ndarray) -> None:
        if self.n >= 0 and len(done_mask) == self.n:
            self.fresh |= np.asarray(done_mask, dtype=bool)

    def act(self, obs: dict[str, np.ndarray], state: ScanState) -> np.ndarray:
        cfg = self.env_config
        n = state.num
        if n != self.n:
            self._alloc(n)
        if self.fresh.any():
            down = wind_from_env(cfg, obs, n)
            for i in np.flatnonzero(self.fresh):
                # A fresh map (no more than the spawn's beam measured): a new campaign, nothing read yet.
                if np.count_nonzero(state.measured[i]) <= 2 * (cfg.spacing_vox + 1):
                    self.found[i] = set()
                    self.revisit[i] = []
                self.downwind[i] = down[i]
                if self.carried_hits is not None and not self.revisit[i]:
                    self._revisits_from_hits(i, state, self.carried_hits)
                self._plan(i, state, down[i])
                self._prepend_revisits(i, state)
            self.carried_hits = None
            self.fresh[:] = False
        if self._observes_gas():
            self._note_gas(obs, state)
        mask = valid_action_mask(state, cfg)
        rows = np.arange(n)
        lead = state.leader_vox
        # Targets reached: on to the next (a loop: consecutive path voxels may coincide after clipping).
        for _ in range(4):
            tgt = self._target()
            at = (self.idx < self.path_len) & np.all(lead == tgt, axis=1)
            if not at.any():
                break
            self._advance(at, lead)
        # Orbiting onto the bearing is no stall (unless the orbit has been given up).
        self.stall += (state.bearing_idx == self.bearing) | (self.orbit_tries >= 12)
        stuck = (self.idx < self.path_len) & (self.stall > self.budget)
        if stuck.any():
            self._advance(stuck, lead)
        tgt = self._target()
        done = self.idx >= self.path_len
        d = tgt - lead
        action = np.full(n, -1, dtype=np.int64)
        undecided = np.ones(n, dtype=bool)

        def choose(cond: np.ndarray, a) -> None:
            nonlocal undecided
            pick = undecided & cond
            action[pick] = a if np.isscalar(a) else np.asarray(a)[pick]
            undecided = undecided & ~pick

        choose(_return_needed(state, cfg) | done, RETURN)
        # The follower onto the crosswind bearing first (climbing where the arc is blocked).
        diff = (self.bearing - state.bearing_idx) % NUM_BEARINGS
        orbit = np.where(diff <= 4, ORBIT_CW, ORBIT_CCW)
        wrong_b = (diff != 0) & (self.orbit_tries < 12)
        self.orbit_tries += wrong_b
        choose(wrong_b & mask[rows, orbit], orbit)
        choose(wrong_b & mask[:, UP] & (lead[:, 2] < state.occupied.shape[3] - 1), UP)
        # Towards the target: climb first, then across (the longer axis first), then down.
        choose((d[:, 2] > 0) & mask[:, UP], UP)
        ns = np.where(d[:, 0] > 0, NORTH, SOUTH)
        ew = np.where(d[:, 1] > 0, EAST, WEST)
        n_first = np.abs(d[:, 0]) >= np.abs(d[:, 1])
        want_n, want_e = d[:, 0] != 0, d[:, 1] != 0
        choose(n_first & want_n & mask[rows, ns], ns)
        choose(want_e & mask[rows, ew], ew)
        choose(want_n & mask[rows, ns], ns)
        horiz = want_n | want_e
        choose(horiz & mask[:, UP], UP)  # blocked: over it
        choose(~horiz & (d[:, 2] < 0) & mask[:, DOWN], DOWN)
        # Boxed in or the target unreachable: skip it, make any valid move, else go home.
        if undecided.any():
            self._advance(undecided & ~done, lead)
        for a in (UP, NORTH, SOUTH, EAST, WEST, DOWN):
            choose(mask[:, a], a)
        choose(np.ones(n, dtype=bool), RETURN)
        return action

    # --- plan ---------------------------------------------------------------------------------------

    def _observes_gas(self) -> bool:
        g = self.env_config.gas
        return g is not None and bool(g.observe)

    def _note_gas(self, obs: dict[str, np.ndarray], state: ScanState) -> None:
        """With `[gas] observe`: the last beam's excess (the gas features) is credited to the layer of
        the leg being flown; when a leg ends and the layers where the plume was read have changed, the
        rest of the sortie is planned again around them (`_plan`)."""
        from lfscan_cli.env.observation import vec_layout
        from lfscan_cli.gas.live import EXCESS_LOG_MAX, EXCESS_SCALE_PPM_M

        g = vec_layout(self.env_config)["gas"].start
        if np.shape(obs["vec"])[1] < g + 4:
            return  # an observation without the gas features (the env does not carry the plume)
        f = np.asarray(obs["vec"][:, g + 3], dtype=np.float64)
        excess = EXCESS_SCALE_PPM_M * np.expm1(np.minimum(f, 1.0) * EXCESS_LOG_MAX)
        for i in range(self.n):
            if self.path_len[i] == 0 or self.idx[i] >= self.path_len[i]:
                continue
            j = int(self.idx[i])
            leg = int(self.path_leg[i, j])
            prev = int(self.path_leg[i, j - 1]) if j > 0 else leg
            # The reading is of the beam just flown: at a leg's first target, the previous leg's end.
            read_leg = prev if leg != prev else leg
            u = self.leg_layer[i][read_leg]
            if excess[i] >= self.found_ppm_m:
                self.found[i].add(u)
                self.hot[i].setdefault(read_leg, []).append(state.leader_vox[i].copy())
            if leg == prev:
                continue
            seg = self._hot_segment(i, prev)
            if seg is not None:
                self.revisit[i].append((seg, u))
            reps = int(self.survey.repeat_passes)
            repeat = (
                np.concatenate([seg[::-1] if k % 2 == 0 else seg for k in range(reps)])
                if seg is not None and reps > 0
                else None
            )
            if self.found[i] != self.planned_found[i]:
                self._plan(i, state, self.downwind[i])
            if repeat is not None:
                self._insert(i, repeat, u, state.leader_vox[i])

    def carry_readings(self, leader_vox: np.ndarray) -> None:
        """`lfscan fly --continue`: the leader voxels where earlier sorties of the campaign read the
        plume (their beams.csv, excess >= `found_ppm_m`). This policy object is new, so its memory of
        the campaign's plume segments is rebuilt from them at the first plan: the parts of the plan's
        legs (flown or not) through those voxels, which the sortie then revisits first."""
        v = np.asarray(leader_vox, dtype=np.int64).reshape(-1, 3)
        self.carried_hits = v if len(v) else None

    def _revisits_from_hits(self, i: int, state: ScanState, hits: np.ndarray) -> None:
        """The campaign's plume segments from carried readings: per leg of the full plan (measured or
        not), the readings on it (within a voxel of its path at its layer) make a segment."""
        _, legs = self.plan_legs(state.occupied[i], self.downwind[i])
        layers = self._last_layers
        pad = int(math.ceil(float(self.survey.repeat_pad_m) / self.env_config.world.voxel_m))
        for leg, u in zip(legs, layers, strict=True):
            dist = np.abs(leg[:, None, :] - hits[None, :, :]).sum(axis=2)  # (K, H)
            on = dist.min(axis=0) <= 1
            if not on.any():
                continue
            near = np.argmin(dist[:, on], axis=0)
            a, b = max(int(near.min()) - pad, 0), min(int(near.max()) + pad, len(leg) - 1)
            if b > a:
                self.revisit[i].append((leg[a : b + 1], int(u)))
                self.found[i].add(int(u))

    def _prepend_revisits(self, i: int, state: ScanState) -> None:
        """At a later sortie's start: every plume segment of the campaign so far, `revisit_passes`
        passes each (back and forth), before the rest of the plan - minutes after the first passes,
        so the meander and the puffs have changed (new samples, where immediate repeats are not)."""
        reps = int(self.survey.revisit_passes)
        if reps <= 0 or not self.revisit[i]:
            return
        pos = state.leader_vox[i].copy()
        parts = []
        todo = list(self.revisit[i])
        while todo:
            # The nearest segment end next.
            best = min(
                range(len(todo)),
                key=lambda k: min(np.abs(todo[k][0][0] - pos).sum(), np.abs(todo[k][0][-1] - pos).sum()),
            )
            seg, u = todo.pop(best)
            if np.abs(seg[-1] - pos).sum() < np.abs(seg[0] - pos).sum():
                seg = seg[::-1]
            path = np.concatenate([seg if k % 2 == 0 else seg[::-1] for k in range(reps)])
            parts.append((path, u))
            pos = path[-1]
        for path, u in reversed(parts):
            self._insert(i, path, u, state.leader_vox[i])

    def _hot_segment(self, i: int, leg: int) -> np.ndarray | None:
        """The part of leg `leg` (a plan's leg, not a repeat) on which the plume read, from
        `repeat_pad_m` before the first to as far after the last reading voxel; None if it did not."""
        hits = self.hot[i].get(leg)
        if not hits or leg in self.repeat_legs[i] or leg >= len(self.legs[i]):
            return None
        path = self.legs[i][leg]
        if len(path) < 2:
            return None
        hv = np.array(hits)
        # Each reading's nearest leg voxel; the span between them, padded along the leg.
        dist = np.abs(path[:, None, :] - hv[None, :, :]).sum(axis=2)
        near = np.argmin(dist, axis=0)
        pad = int(math.ceil(float(self.survey.repeat_pad_m) / self.env_config.world.voxel_m))
        a, b = max(int(near.min()) - pad, 0), min(int(near.max()) + pad, len(path) - 1)
        seg = path[a : b + 1]
        return seg if len(seg) >= 2 else None

    def _insert(self, i: int, path_part: np.ndarray, layer: int, lead: np.ndarray) -> None:
        """Pair i flies `path_part` next (a repeat over the plume), then the rest of its plan."""
        j = int(self.idx[i])
        k = len(self.legs[i])
        self.legs[i].append(path_part)
        self.leg_layer[i].append(int(layer))
        self.leg_mid[i].append(False)
        self.repeat_legs[i].add(k)
        rest = self.path[i, j : self.path_len[i]].copy()
        rest_leg = self.path_leg[i, j : self.path_len[i]].copy()
        path = np.concatenate([path_part, rest])
        path_leg = np.concatenate([np.full(len(path_part), k, dtype=np.int64), rest_leg])
        self._set_path(i, path, path_leg)
        self.stall[i] = 0
        self.budget[i] = int(np.abs(path[0] - lead).sum()) + self.stall_steps

    def _alloc(self, n: int) -> None:
        self.n = n
        self.found: list[set[int]] = [set() for _ in range(n)]
        """Per pair: nominal layers of the legs on which a beam read the plume (this campaign)."""
        self.hot: list[dict[int, list[np.ndarray]]] = [{} for _ in range(n)]
        """Per pair: the leader voxels where the plume read, per leg of the current plan."""
        self.repeat_legs: list[set[int]] = [set() for _ in range(n)]
        """Per pair: the legs of the current plan that are repeat passes (never repeated again)."""
        self.revisit: list[list[tuple[np.ndarray, int]]] = [[] for _ in range(n)]
        """Per pair: the campaign's plume segments (leader voxels, layer), revisited by later sorties."""
        self.planned_found: list[set[int]] = [set() for _ in range(n)]
        self.leg_layer: list[list[int]] = [[] for _ in range(n)]
        self.leg_mid: list[list[bool]] = [[] for _ in range(n)]
        """Per pair: whether each planned leg is on a plane between the configured ones (or beyond)."""
        self.path_leg = np.zeros((n, 1), dtype=np.int64)
        self.downwind = np.zeros((n, 2))
        self.fresh = np.ones(n, dtype=bool)
        self.paths = [np.zeros((0, 3), dtype=np.int64) for _ in range(n)]
        self.legs = [[] for _ in range(n)]
        self.path = np.zeros((n, 1, 3), dtype=np.int64)
        self.path_len = np.zeros(n, dtype=np.int64)
        self.idx = np.zeros(n, dtype=np.int64)
        self.stall = np.zeros(n, dtype=np.int64)
        self.budget = np.zeros(n, dtype=np.int64)
        self.bearing = np.zeros(n, dtype=np.int64)
        self.orbit_tries = np.zeros(n, dtype=np.int64)

    def _target(self) -> np.ndarray:
        i = np.minimum(self.idx, np.maximum(self.path_len - 1, 0))
        return self.path[np.arange(self.n), i]

    def _advance(self, rows: np.ndarray, lead: np.ndarray) -> None:
        self.idx[rows] += 1
        self.stall[rows] = 0
        tgt = self._target()
        self.budget[rows] = np.abs(tgt[rows] - lead[rows]).sum(axis=1) + self.stall_steps

    def plan_legs(self, occupied: np.ndarray, downwind: np.ndarray) -> tuple[int, list[np.ndarray]]:
        """(bearing, legs) for one pair in world `occupied` (X, Y, Z) with wind towards `downwind`:
        every leg a (K, 3) array of leader voxels along one crosswind line at one layer, in the
        priority order (lowest layer first, zig-zag over the planes), each 6-connected except where
        the terrain makes a column unusable."""
        cfg = self.env_config
        vm = cfg.world.voxel_m
        x, y, z = occupied.shape
        d = np.asarray(downwind, dtype=np.float64)
        c = np.array([-d[1], d[0]])  # crosswind, 90 deg clockwise of downwind
        b = crosswind_bearing(d)
        off = self.offsets[b]
        centre, (side_lo, side_hi), inside = self.survey.area(occupied.shape, vm, d)
        margin = float(self.survey.margin_m)
        # Beams reach from the leader along the follower's offset: the leader's line is shifted back.
        proj = float(off[0] * c[0] + off[1] * c[1]) * vm
        ground = _ground_top(occupied)
        layers = self._layers(ground, inside, vm, z)
        legs: list[np.ndarray] = []
        self._last_layers: list[int] = []
        self._last_mid: list[bool] = []
        # Then, for the sorties after the plan: the planes between (and one beyond) at the same layers.
        mid = [0.5 * (a + b_) for a, b_ in zip(self.planes_m[:-1], self.planes_m[1:], strict=True)]
        beyond = (
            [self.planes_m[-1] + (self.planes_m[-1] - self.planes_m[-2])] if len(self.planes_m) > 1 else []
        )
        for is_mid, planes in ((False, self.planes_m), (True, tuple(mid + beyond))):
            for li, u in enumerate(layers):
                order = planes if li % 2 == 0 else planes[::-1]
                for pi, s in enumerate(order):
                    if s < self.survey.near_plane_m and u not in self._levels:
                        continue  # near the release the plume is still at its ground's level
                    p0 = centre + s * d + (side_lo - margin) * c
                    p1 = centre + s * d + (side_hi + margin - proj) * c
                    if (li * len(order) + pi) % 2 == 1:
                        p0, p1 = p1, p0
                    leg = self._leg(occupied, staircase(p0, p1, vm), off, u)
                    # A line the terrain lifts almost everywhere is a higher layer's line (or flies
                    # over a hill that hides the plume at this layer): left out.
                    if len(leg) >= 3 and (leg[:, 2] == u).mean() >= self.min_on_layer_frac:
                        legs.append(leg)
                        self._last_layers.append(int(u))
                        self._last_mid.append(is_mid)
        return b, legs

    def _layers(self, ground, inside, vm, z) -> list[int]:
        """Absolute layers (up index) for the release area, in the order flown: the area's ground
        levels and up to `stack_layers` - 1 above each, lowest first."""
        x, y = ground.shape
        n_c = (np.arange(x) + 0.5) * vm
        e_c = (np.arange(y) + 0.5) * vm
        # Every column a release in the area can stand on.
        area = inside(np.stack(np.meshgrid(n_c, e_c, indexing="ij"), -1))
        g = ground[area & (ground < z - 1)]
        if not len(g):
            g = ground[ground < z - 1]
        if not len(g):
            self._levels = set()
            return []
        # A release's plume stays at its ground's altitude: the layers of the area's ground levels and
        # up to `stack_layers` - 1 above each, lowest first (a low plume shows in the valleys of a
        # line the terrain lifts elsewhere; the stack then follows it up).
        levels = np.unique(g)
        self._levels = {int(lv) for lv in levels}
        layers = {int(lv) + k for lv in levels for k in range(self.stack_layers)}
        return sorted(u for u in layers if u < z - 1)

    def _leg(self, occupied: np.ndarray, cells: np.ndarray, off: np.ndarray, u: int) -> np.ndarray:
        """Leader voxels of one line at layer >= u: per column the lowest layer from u up with open sky
        above the leader and the follower (both inside); columns without one are left out."""
        x, y, z = occupied.shape
        fol = cells + off[None, :2]
        inside = (
            (cells[:, 0] >= 0)
            & (cells[:, 0] < x)
            & (cells[:, 1] >= 0)
            & (cells[:, 1] < y)
            & (fol[:, 0] >= 0)
            & (fol[:, 0] < x)
            & (fol[:, 1] >= 0)
            & (fol[:, 1] < y)
        )
        cells, fol = cells[inside], fol[inside]
        if not len(cells):
            return np.zeros((0, 3), dtype=np.int64)
        # Open sky above both (never under a canopy or an overhang): from the higher column top up.
        ground = _ground_top(occupied)
        lay = np.maximum(np.maximum(ground[cells[:, 0], cells[:, 1]], ground[fol[:, 0], fol[:, 1]]), u)
        ok = lay < z
        return np.concatenate([cells[ok], lay[ok, None]], axis=1).astype(np.int64)

    def _plan(self, i: int, state: ScanState, downwind: np.ndarray) -> None:
        """Pair i's path from here: the legs not yet measured, each from its end nearer to the pair
        (the previous leg's end). Once the plume has been read on some layers (`[gas] observe`), the
        legs from one layer below the lowest of them to one above the highest go first on the planes,
        then the others; the planes in between stay after all of these."""
        b, legs = self.plan_legs(state.occupied[i], downwind)
        layers, mids = self._last_layers, self._last_mid
        meas = state.measured[i]
        todo = [
            k
            for k, leg in enumerate(legs)
            if meas[leg[:, 0], leg[:, 1], leg[:, 2]].mean() < self.skip_measured_frac
        ]
        found = self.found[i]
        if found:
            lo, hi = min(found) - 1, max(found) + 1
            # Stable: the plan's order within. The planes in between stay last: with the plume found,
            # heights on the planes (its top) matter more than more distances.
            todo.sort(key=lambda k: (mids[k], not lo <= layers[k] <= hi))
        self.planned_found[i] = set(found)
        pos = state.leader_vox[i].copy()
        out, out_layer, out_mid = [], [], []
        for k in todo:
            leg = legs[k]
            if np.abs(leg[-1] - pos).sum() < np.abs(leg[0] - pos).sum():
                leg = leg[::-1]
            out.append(leg)
            out_layer.append(layers[k])
            out_mid.append(mids[k])
            pos = leg[-1]
        self.legs[i] = out
        self.leg_layer[i] = out_layer
        self.leg_mid[i] = out_mid
        # Leg ids are the new plan's: readings of the old legs are done with (their repeats decided).
        self.hot[i] = {}
        self.repeat_legs[i] = set()
        path = np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)
        path_leg = np.repeat(np.arange(len(out)), [len(leg) for leg in out]) if out else np.zeros(0, np.int64)
        self._set_path(i, path, path_leg)
        self.stall[i] = 0
        self.budget[i] = (np.abs(path[0] - state.leader_vox[i]).sum() if len(path) else 0) + self.stall_steps
        self.bearing[i] = b
        self.orbit_tries[i] = 0

    def _set_path(self, i: int, path: np.ndarray, path_leg: np.ndarray) -> None:
        """Pair i's path (leader voxels) and each voxel's leg id, flown from its start."""
        self.paths[i] = path
        if len(path) > self.path.shape[1]:
            grown = np.zeros((self.n, len(path), 3), dtype=np.int64)
            grown[:, : self.path.shape[1]] = self.path
            self.path = grown
            grown_leg = np.zeros((self.n, len(path)), dtype=np.int64)
            grown_leg[:, : self.path_leg.shape[1]] = self.path_leg
            self.path_leg = grown_leg
        self.path[i, : len(path)] = path
        self.path_leg[i, : len(path)] = path_leg
        self.path_len[i] = len(path)
        self.idx[i] = 0


def _ground_top(occupied: np.ndarray) -> np.ndarray:
    """(X, Y) 1 + the highest occupied up index per column (0 if none), as World.ground_top_vox."""
    z = occupied.shape[2]
    top = z - np.argmax(occupied[:, :, ::-1], axis=2)
    return np.where(occupied.any(axis=2), top, 0).astype(np.int64)
