"""The gas features of a policy's observation, one definition for the env and for flights.

A policy trained with `[gas] observe` reads `GAS_OBS_FIXED + bn * be` features at the end of `vec`
(`gas_feature_count`):

- the downwind unit vector in the grid's frame (north, east): where the wind blows to;
- the wind speed at the reference height / 10 m/s, at most 1;
- the last beam's excess over background, as `excess_feature`;
- the largest excess of the sortie so far;
- per horizontal block (`gas_blocks`: the env's `coarse_blocks` north x east, 4 x 4 when those are
  off; north-major) the largest excess of the beams taken with the leader in that block;
- with `[gas] observe_frame`, 3 more (`frame_features`): the leader's downwind and crosswind offset
  from the grid's centre and its height above the ground of its column (in flight: the leader's
  voxel at the decision, as the policy's state has it).

Excess features are `excess_feature(x) = min(log1p(max(x, 0) / 5 ppm*m) / 6, 1)`. `write_gas_features`
turns the five quantities into the features; the batched env (`env/batched.py`) and the flight loop
both call it, so the two cannot drift apart.

In the env every step has one beam (between the pair's voxel centres after the step; its excess is
0 when the line is blocked), noise-free. In flight the laser measures at its own rate (10 Hz) while
the pair moves, with the sensor's noise: `LiveGasFeatures` reads the run's `beams.csv` as the
recorder writes it and, at each decision of the policy, folds in the beams written since the
previous decision, so that the policy sees what the env would have shown it:

- "last" is the step's beam (`step_beam`): the mean excess of the step's beams taken with the leader
  and the follower in the decision's voxels (where the pair hovers on arrival, as the env's beam is
  between the voxels after the step; the value of those beams when they are constant), or the newest
  beam of the step when none was taken there; 0 when none was measured since the previous decision
  (all blocked, stale or out of range: the env's blocked beam);
- the largest excess and the block map take every beam and the step's beam;
- the features start with the mission, as the env's episode starts at the launch voxels with nothing
  measured: the beams of the take-off and the climb to formation (read at the first decision) are
  in beams.csv (and the reconstruction) but not in the features (`take_off_beams` in its record);
- every excess first goes through `noise_gate`: below NOISE_GATE_SIGMA (4) standard deviations of
  the flight's sensor's stated noise (`[gas.sensor]` noise_ppm_m and noise_rel of the reading; over
  sqrt(n) for the step's mean of n beams) it is 0 (the env's noise-free beams show 0 where no plume
  is; without the gate noise alone put about 0.08 into every block the pair flew through), above it
  the excess is unchanged; with a noise-free sensor (None) nothing changes.

The excess is the beam's `ppm_m` minus the background the policy's env assumes (`[gas]
background_ppm`) times the beam's length (from its two ends as written), the block is that of the
leader's voxel at the beam. The wind is what the operator is told (a met station): the flight's
`--gas` `[gas.wind]`, speed and direction as configured (the simulated turbulence's meander is not
known to the operator).

A campaign's later sortie (`fly --continue`) has the earlier sorties' beams at the head of its
beams.csv (`carried`): they feed the largest excess and the block map from the first decision on
(the same plume: `fly --continue` refuses a run simulated with another one; the block map is the
campaign's memory of where the plume was found, as the measured map is its memory of what was
seen), but never "last", which is this sortie's step beam.

`replay_features` recomputes every decision's features from a finished run's beams.csv and the
counts and voxels the flight logged, for checks and analysis.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

EXCESS_SCALE_PPM_M = 5.0
"""Excess scale of `excess_feature`, ppm*m."""
EXCESS_LOG_MAX = 6.0
"""log1p(excess / scale) at which `excess_feature` saturates at 1."""
GAS_OBS_FIXED = 5
"""Gas features before the block map: downwind north, east, speed, last excess, largest excess."""
GAS_OBS_FRAME = 3
"""`[gas] observe_frame`: downwind offset, crosswind offset, height above ground (after the block map)."""
WIND_SPEED_SCALE_MPS = 10.0
"""The speed feature is speed / this, at most 1."""


def excess_feature(excess_ppm_m) -> np.ndarray:
    """Beam excess (ppm*m) -> the observation's [0, 1] feature, min(log1p(x / 5) / 6, 1)."""
    x = np.maximum(np.asarray(excess_ppm_m, dtype=np.float64), 0.0)
    return np.minimum(np.log1p(x / EXCESS_SCALE_PPM_M) / EXCESS_LOG_MAX, 1.0)


def gas_blocks(env_config) -> tuple[int, int]:
    """(north, east) blocks of the gas excess map: the env's coarse blocks, or 4 x 4 when those are off."""
    b = env_config.coarse_blocks
    return (int(b[0]), int(b[1])) if b[0] > 0 else (4, 4)


def gas_feature_count(env_config) -> int:
    """Features `write_gas_features` writes for this env config (observing or not)."""
    bn, be = gas_blocks(env_config)
    g = getattr(env_config, "gas", None)
    frame = g is not None and bool(getattr(g, "observe_frame", False))
    return GAS_OBS_FIXED + bn * be + (GAS_OBS_FRAME if frame else 0)


def frame_features(downwind_ne, leader_vox, ground_top_vox, shape) -> np.ndarray:
    """(N, 3) the leader in the wind's frame: downwind and crosswind offset of its voxel centre from the
    grid's centre over half the grid's shorter edge (clipped to [-1, 1]; crosswind = downwind turned 90
    deg to the right, north-east-up), and its height above its column's ground top / grid height.

    `downwind_ne` (N, 2) downwind unit vector (north, east); `leader_vox` (N, 3); `ground_top_vox` (N,)
    the ground top of the leader's column (`World.ground_top_vox()`); `shape` the grid (X, Y, Z).
    Voxel units throughout, so the voxel edge cancels.
    """
    w = np.asarray(downwind_ne, dtype=np.float64)
    lv = np.asarray(leader_vox, dtype=np.float64)
    x, y, z = shape
    dn = lv[:, 0] + 0.5 - 0.5 * x
    de = lv[:, 1] + 0.5 - 0.5 * y
    half = 0.5 * min(x, y)
    out = np.empty((len(lv), GAS_OBS_FRAME))
    out[:, 0] = np.clip((dn * w[:, 0] + de * w[:, 1]) / half, -1.0, 1.0)
    # Right of downwind in a north-east frame: (n, e) -> (-e, n) (north (1, 0) -> east (0, 1)).
    out[:, 1] = np.clip((dn * -w[:, 1] + de * w[:, 0]) / half, -1.0, 1.0)
    out[:, 2] = np.clip((lv[:, 2] - np.asarray(ground_top_vox, dtype=np.float64)) / z, 0.0, 1.0)
    return out


def block_index(leader_vox, shape, blocks: tuple[int, int]) -> np.ndarray:
    """(M,) horizontal block (north-major) of leader voxels (M, 3) in a grid of `shape`; voxels
    outside the grid count in the nearest block."""
    v = np.asarray(leader_vox, dtype=np.int64).reshape(-1, 3)
    bn, be = blocks
    x, y = int(shape[0]), int(shape[1])
    en, ee = -(-x // bn), -(-y // be)
    n = np.clip(v[:, 0], 0, x - 1)
    e = np.clip(v[:, 1], 0, y - 1)
    return (n // en) * be + e // ee


def write_gas_features(
    out: np.ndarray, downwind_ne, speed_mps, last_excess, max_excess, block_max, frame=None
) -> None:
    """Write the gas features of N pairs into `out` (N, GAS_OBS_FIXED + B [+ GAS_OBS_FRAME]), in place.

    `downwind_ne` (N, 2) unit vector the wind blows towards (north, east); `speed_mps` (N,) at the
    reference height; `last_excess`, `max_excess` (N,) and `block_max` (N, B) in ppm*m; `frame`
    (N, 3) `frame_features` when the config observes the frame, else None.
    """
    out[:, 0:2] = downwind_ne
    out[:, 2] = np.minimum(np.asarray(speed_mps) / WIND_SPEED_SCALE_MPS, 1.0)
    out[:, 3] = excess_feature(last_excess)
    out[:, 4] = excess_feature(max_excess)
    nb = np.shape(block_max)[1]
    out[:, GAS_OBS_FIXED : GAS_OBS_FIXED + nb] = excess_feature(block_max)
    if frame is not None:
        out[:, GAS_OBS_FIXED + nb :] = frame


NOISE_GATE_SIGMA = 4.0
"""In flight, an excess counts only above this many standard deviations of the sensor's stated noise
(`noise_gate`); the env's beams are noise-free, and a noise-free sensor's excesses pass unchanged."""


def beam_excess(beams, world, background_ppm: float) -> tuple[np.ndarray, np.ndarray]:
    """(excess ppm*m (M,), leader voxel (M, 3)) of beams (gas.Beams) over a background in ppm."""
    excess, vox, _ = _beam_geometry(beams, world, background_ppm)
    return excess, vox


def _beam_geometry(beams, world, background_ppm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a, b = beams.local_m(world)
    length_m = np.linalg.norm(b - a, axis=1)
    excess = np.asarray(beams.ppm_m, dtype=np.float64) - float(background_ppm) * length_m
    v = world.voxel_m
    return excess, np.floor(a / v).astype(np.int64), np.floor(b / v).astype(np.int64)


def noise_sd_ppm_m(reading_ppm_m, sensor) -> np.ndarray:
    """The sensor's stated noise of a reading, ppm*m: sqrt(noise_ppm_m^2 + (noise_rel * reading)^2), as
    the simulated laser draws it (`gas.beams.BeamSimulator`); 0 for `sensor` None (noise-free)."""
    r = np.asarray(reading_ppm_m, dtype=np.float64)
    if sensor is None:
        return np.zeros_like(r)
    return np.sqrt(float(sensor.noise_ppm_m) ** 2 + (float(sensor.noise_rel) * r) ** 2)


def noise_gate(excess_ppm_m, reading_ppm_m, sensor, n=1) -> np.ndarray:
    """Excess (ppm*m) with what the sensor's noise alone could show set to 0: an excess of the mean of
    `n` readings counts only above NOISE_GATE_SIGMA x the noise / sqrt(n) (a noise-only beam passes
    with probability 3e-5); above it, and for a noise-free sensor (`sensor` None, the env's beams),
    it is unchanged."""
    x = np.asarray(excess_ppm_m, dtype=np.float64)
    sd = noise_sd_ppm_m(reading_ppm_m, sensor) / np.sqrt(np.maximum(np.asarray(n, dtype=np.float64), 1.0))
    return np.where(x > NOISE_GATE_SIGMA * sd, x, 0.0)


class LiveGasFeatures:
    """A policy's gas features from the beams of a flight as they are written (module docstring).

    `beams_path`: the run's beams.csv (may not exist yet); `env_config`: the policy's (blocks,
    background); `wind`: the operator's WindConfig; `carried`: rows at the head of the file from
    earlier sorties; `sensor`: the flight's SensorConfig (`--gas` `[gas.sensor]`), whose stated noise
    `noise_gate` keeps out of the features (None: noise-free beams, taken as they are).
    """

    def __init__(
        self, beams_path: str | Path, world, env_config, wind, *, carried: int = 0, sensor=None
    ) -> None:
        from lfscan_cli.gas.plume import wind_to_unit

        self.path = Path(beams_path)
        self.world = world
        self.blocks = gas_blocks(env_config)
        gas = getattr(env_config, "gas", None)
        self.background_ppm = float(gas.background_ppm) if gas is not None else 1.9
        wn, we = wind_to_unit(wind.from_deg)
        self.downwind_ne = np.array([float(wn), float(we)])
        self.speed_mps = float(wind.speed_mps)
        self.carried = int(carried)
        self.sensor = sensor
        self.frame = bool(getattr(gas, "observe_frame", False)) if gas is not None else False
        self.count = gas_feature_count(env_config)
        self._ground_top = world.ground_top_vox() if self.frame else None
        self.rows = 0
        """Beams read so far (carried ones included)."""
        self.decisions = 0
        """Decisions so far (`step` calls)."""
        self.last_ppm_m = 0.0
        self.max_ppm_m = 0.0
        self.block_max = np.zeros(self.blocks[0] * self.blocks[1])
        self.feed_error: Any = None
        """None, or a callable returning why the beams stopped coming (the flight's recorder failed)."""
        self._own: list[tuple[np.ndarray, ...]] = []
        """This step's own beams so far: (excess, reading, leader voxel, follower voxel) arrays."""
        self._offset = 0
        self._header = True

    def _read_new(self):
        """The complete rows appended to the file since the last call, as gas.Beams (maybe empty)."""
        from lfscan_cli.errors import GasError
        from lfscan_cli.gas.beamsfile import BEAMS_COLUMNS, Beams

        try:
            with self.path.open("rb") as f:
                f.seek(self._offset)
                chunk = f.read()
        except FileNotFoundError:
            chunk = b""
        except OSError as e:
            raise GasError(f"cannot read the flight's beams {self.path}: {e.strerror or e}") from None
        end = chunk.rfind(b"\n") + 1  # a row being written is read at the next decision
        lines = chunk[:end].splitlines()
        self._offset += end
        if self._header and lines:
            if lines[0].decode("utf-8", "replace").strip() != ",".join(BEAMS_COLUMNS):
                raise GasError(f"{self.path}: not a beams file written by lfscan (header {lines[0][:80]!r})")
            lines = lines[1:]
            self._header = False
        try:
            rows = np.array(
                [[float(x) for x in ln.split(b",")] for ln in lines if ln.strip()], dtype=np.float64
            )
            rows = rows.reshape(-1, len(BEAMS_COLUMNS))
        except ValueError:
            raise GasError(
                f"{self.path}: a row after byte {self._offset - end} is not {len(BEAMS_COLUMNS)} numbers"
            ) from None
        return Beams(rows[:, 0], rows[:, 1:4], rows[:, 4:7], rows[:, 7])

    def feed(self, beams, *, own: bool = True) -> int:
        """Fold beams (gas.Beams, in file order, continuing the rows so far) into the largest excess and
        the block map (each beam through `noise_gate`); returns this sortie's beams among them, which
        are kept for the step's beam (`step`). `own` False: this sortie's beams are read past, not
        folded in (the take-off's, before the first decision); carried ones always are."""
        m = len(beams)
        if m == 0:
            return 0
        excess, vox, fvox = _beam_geometry(beams, self.world, self.background_ppm)
        reading = np.asarray(beams.ppm_m, dtype=np.float64)
        gated = noise_gate(excess, reading, self.sensor)
        blk = block_index(vox, self.world.shape, self.blocks)
        mine = np.arange(self.rows, self.rows + m) >= self.carried
        fold = ~mine | own
        if fold.any():
            np.maximum.at(self.block_max, blk[fold], gated[fold])
            self.max_ppm_m = max(self.max_ppm_m, float(np.max(gated[fold])))
        self.rows += m
        if mine.any() and own:
            self._own.append((excess[mine], reading[mine], vox[mine], fvox[mine]))
        return int(mine.sum())

    def step_beam(self, leader_vox=None, follower_vox=None) -> tuple[float, int]:
        """(excess ppm*m, beams averaged) of this step's beam, folded into the largest excess and the block
        map, as the env's: the env measures one beam
        per step, between the pair's voxels after the step. Here: the mean of this step's beams taken
        with the leader and the follower in the decision's voxels (the pair hovering where it arrived;
        when the readings are constant it is their value), through `noise_gate` with the noise of
        that mean; without such a beam (or the voxels), the newest beam of the step; (0, 0) without
        any (all blocked, stale or out of range: the env's blocked beam)."""
        if not self._own:
            return 0.0, 0
        excess, reading, lv, fv = (np.concatenate(c) for c in zip(*self._own, strict=True))
        sel = np.zeros(len(excess), dtype=bool)
        if leader_vox is not None and follower_vox is not None:
            sel = np.all(lv == np.asarray(leader_vox).reshape(1, 3), axis=1)
            sel &= np.all(fv == np.asarray(follower_vox).reshape(1, 3), axis=1)
        if not sel.any():
            sel[-1] = True
        n = int(sel.sum())
        x = float(noise_gate(float(excess[sel].mean()), float(reading[sel].mean()), self.sensor, n))
        # The step's beam is in the map too (the mean can show what no single noisy beam could).
        k = block_index(lv[np.flatnonzero(sel)[-1]], self.world.shape, self.blocks)[0]
        self.block_max[k] = max(self.block_max[k], x)
        self.max_ppm_m = max(self.max_ppm_m, x)
        return x, n

    def step(self, beams, leader_vox=None, follower_vox=None) -> tuple[np.ndarray, dict[str, Any]]:
        """One decision from the beams since the previous one (gas.Beams) and the pair's voxels (3,)
        (the leader's needed with `observe_frame`; both for the step's beam, `step_beam`): (features
        (F,) float32, the record for the step log: rows read, this sortie's new beams, the beams the
        step's beam averages, the features, the voxels)."""
        first = self.decisions == 0  # the env's episode starts with nothing measured: no take-off beams
        new = self.feed(beams, own=not first)
        self.last_ppm_m, averaged = self.step_beam(leader_vox, follower_vox)
        self._own = []
        self.decisions += 1
        frame = None
        if self.frame:
            if leader_vox is None:
                raise ValueError("observe_frame: the gas features need the leader's voxel")
            lv = np.asarray(leader_vox, dtype=np.int64).reshape(1, 3)
            x, y, _ = self.world.shape
            g = self._ground_top[min(max(int(lv[0, 0]), 0), x - 1), min(max(int(lv[0, 1]), 0), y - 1)]
            frame = frame_features(self.downwind_ne[None], lv, np.array([g]), self.world.shape)
        out = np.zeros((1, self.count), dtype=np.float32)
        write_gas_features(
            out,
            self.downwind_ne[None],
            np.array([self.speed_mps]),
            np.array([self.last_ppm_m]),
            np.array([self.max_ppm_m]),
            self.block_max[None],
            frame,
        )
        rec: dict[str, Any] = {
            "beams_read": self.rows,
            "new_beams": new,
            "step_beams": averaged,
            "features": [float(x) for x in out[0]],
        }
        if first:
            rec["take_off_beams"] = new  # in beams.csv, not in the features
        if leader_vox is not None:
            rec["leader_vox"] = [int(v) for v in np.asarray(leader_vox).reshape(3)]
        if follower_vox is not None:
            rec["follower_vox"] = [int(v) for v in np.asarray(follower_vox).reshape(3)]
        return out[0], rec

    def decide(self, leader_vox=None, follower_vox=None) -> tuple[np.ndarray, dict[str, Any]]:
        """At a decision of the flight: `step` with the rows written to the file since the previous one.

        GasError (the flight returns both vehicles) when the file cannot be read or `feed_error` says
        the beams stopped: the policy would fly on features that no longer change."""
        from lfscan_cli.errors import GasError

        why = self.feed_error() if self.feed_error is not None else None
        if why:
            raise GasError(f"the laser's beams stopped ({why}): the policy's gas features would go blind")
        return self.step(self._read_new(), leader_vox, follower_vox)


def replay_features(
    beams,
    world,
    env_config,
    wind,
    decisions,
    *,
    carried: int = 0,
    leader_vox=None,
    follower_vox=None,
    sensor=None,
) -> np.ndarray:
    """(D, F) the features of each decision from a run's beams (gas.Beams) and, per decision, the rows
    it had read (`beams_read` of the step log, in order), the pair's voxels (`leader_vox`,
    `follower_vox` of the log; None: not logged) and the flight's sensor (its noise gate)."""
    live = LiveGasFeatures(Path("beams.csv"), world, env_config, wind, carried=carried, sensor=sensor)
    lvs = [None] * len(decisions) if leader_vox is None else list(leader_vox)
    fvs = [None] * len(decisions) if follower_vox is None else list(follower_vox)
    out = [
        live.step(beams.subset(np.arange(live.rows, int(n))), lv, fv)[0]
        for n, lv, fv in zip(decisions, lvs, fvs, strict=True)
    ]
    return np.array(out, dtype=np.float32).reshape(len(out), live.count)
