"""The plume inside the scan environment (`[gas]` in a training config): a beam value per pair per step.

Each pair carries its own plume: the sources and the wind as arrays with the pair axis first, filled
at every reset. Without `[gas.episode] randomize` every pair gets the `[gas]` plume, each source
standing `height_m` above the ground of its column in the pair's world (the same release in every
world); with it, each episode draws one source and its wind (`EpisodePlumeConfig`) from the env's
counter-based streams. Steady plume (the env has no clock), background included; the beam is the
exact integral between the two UAVs' voxel centres (the adaptive kernel of flights, `gas/beams.py`),
counted only where the env's own beam rule finds the line clear.

Gas features of the observation (`[gas] observe`, `gas_obs_size`): the downwind unit vector in the
grid's frame (north, east: what a met station tells the operator), the wind speed / 10 m/s, the last
beam's excess, the episode's largest excess, and per coarse horizontal block (the env's
`coarse_blocks` north x east, 4 x 4 when off) the largest excess of the beams taken with the leader
in that block; excesses as `excess_feature` = min(log1p(excess / 5 ppm*m) / 6, 1). With `[gas]
observe_frame` 3 more (`frame_features`): the leader's downwind and crosswind offset from the grid's
centre / half the grid's shorter edge (clipped to [-1, 1]) and its height above the ground of its
column / grid height (0 at the lowest free voxel): where the pair is relative to a plume released
upwind of the surveyed area, and how low it flies. The feature definitions are in `gas/live.py`
(`write_gas_features`), which flights use too.

Reward hooks (all 0 by default): `r_gas_found` once per episode for the first beam whose excess
reaches `FOUND_PPM_M`, `r_gas_high` per step times the height feature while none has (`search_penalty`).
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.gas.beams import beam_excess_ppm_m
from lfscan_cli.gas.config import STABILITY_CLASSES, GasConfig, SourceConfig, WindConfig
from lfscan_cli.gas.live import (  # noqa: F401 - the feature definitions, shared with flights
    EXCESS_LOG_MAX,
    EXCESS_SCALE_PPM_M,
    GAS_OBS_FIXED,
    GAS_OBS_FRAME,
    block_index,
    excess_feature,
    frame_features,
    gas_blocks,
    gas_feature_count,
)
from lfscan_cli.gas.plume import _ground_up_m, gaussian_ppm, wind_row, wind_to_unit

GAS_DRAW_BASE = 16
"""First draw index of the per-episode plume in the env's streams (the reset uses 0 and 1)."""
FOUND_PPM_M = 5.0
"""A beam excess at least this (the sensor's default detection floor, ppm*m) finds the plume."""

# Per source: north_m, east_m, ground_up_m, height_m, rate_g_s, transport_speed_mps.
SRC_FIELDS = 6
# Per pair: downwind north, east, wind speed at reference (m/s), Briggs ay, by, cy, az, bz, cz, class.
WIND_FIELDS = 10


def gas_obs_size(env_config) -> int:
    """Gas features in `vec` (0 without `[gas]` or without `observe`)."""
    g = env_config.gas
    if g is None or not g.observe:
        return 0
    return gas_feature_count(env_config)


class EnvPlume:
    """Per-pair plumes for N pairs in a pool of worlds that share a shape and voxel edge."""

    def __init__(self, config: GasConfig, worlds, env_config) -> None:
        self.config = config
        self.worlds = worlds
        self.voxel_m = float(worlds[0].voxel_m)
        self.shape = worlds[0].shape
        self.randomize = config.episode.randomize
        self.num_sources = 1 if self.randomize else len(config.sources)
        self.ppm_per_g_m3 = config.ppm_per_g_m3
        self.s0sq = config.source_sigma_m**2
        self.blocks = gas_blocks(env_config)
        self._ground_top = [w.ground_top_vox() for w in worlds]
        self.ground_top = np.stack(self._ground_top).astype(np.int16)
        """(worlds, X, Y) the ground top of every column (`World.ground_top_vox`), for the frame features."""
        if not self.randomize:
            # The fixed plume: its sources' grounds per world, its wind once.
            self._fixed_ground = np.array(
                [[_ground_up_m(w, s.north_m, s.east_m) for s in config.sources] for w in worlds]
            )
            self._fixed_wind = self._wind_row(config.wind)

    # --- per-episode plumes -----------------------------------------------------------------------

    def _wind_row(self, wind: WindConfig) -> np.ndarray:
        return wind_row(wind)

    def fill(self, rows, world_idx, uniforms, sources_out: np.ndarray, wind_out: np.ndarray) -> None:
        """Write the plumes of pairs `rows` (their new episodes in worlds `world_idx`).

        `uniforms` (len(rows), 7): the episode's draws in [0, 1) (only used when randomising).
        """
        cfg = self.config
        if not self.randomize:
            for k, s in enumerate(cfg.sources):
                w = cfg.wind
                us = float(w.speed_at(max(s.height_m, w.min_transport_height_m)))
                sources_out[rows, k] = [s.north_m, s.east_m, 0.0, s.height_m, s.rate_g_s, us]
                sources_out[rows, k, 2] = self._fixed_ground[world_idx, k]
            wind_out[rows] = self._fixed_wind
            return
        for r, wi, u in zip(np.atleast_1d(rows), np.atleast_1d(world_idx), uniforms, strict=True):
            src, wind = self.draw(int(wi), u)
            us = float(wind.speed_at(max(src.height_m, wind.min_transport_height_m)))
            ground = _ground_up_m(self.worlds[int(wi)], src.north_m, src.east_m)
            sources_out[r, 0] = [src.north_m, src.east_m, ground, src.height_m, src.rate_g_s, us]
            wind_out[r] = self._wind_row(wind)

    def draw(self, world_idx: int, u) -> tuple[SourceConfig, WindConfig]:
        """The source and wind of one episode from its 7 uniform draws (see EpisodePlumeConfig)."""
        import dataclasses

        ep = self.config.episode
        base = self.config.wind
        speed = ep.speed_mps[0] + u[0] * (ep.speed_mps[1] - ep.speed_mps[0])
        from_deg = 360.0 * u[1]
        cls = ep.stabilities[min(int(u[2] * len(ep.stabilities)), len(ep.stabilities) - 1)]
        lo, hi = np.log(ep.rate_g_s[0]), np.log(ep.rate_g_s[1])
        rate = float(np.exp(lo + u[3] * (hi - lo)))
        x, y, _ = self.shape
        vm = self.voxel_m
        edge = min(x, y) * vm
        up = edge * (ep.upwind_frac[0] + u[4] * (ep.upwind_frac[1] - ep.upwind_frac[0]))
        side = edge * (ep.crosswind_frac[0] + u[5] * (ep.crosswind_frac[1] - ep.crosswind_frac[0]))
        height = ep.height_m[0] + u[6] * (ep.height_m[1] - ep.height_m[0])
        wn, we = wind_to_unit(from_deg)
        n = float(np.clip(0.5 * x * vm - up * wn - side * we, 0.0, x * vm - 1e-6))
        e = float(np.clip(0.5 * y * vm - up * we + side * wn, 0.0, y * vm - 1e-6))
        wind = dataclasses.replace(base, speed_mps=float(speed), from_deg=float(from_deg), stability=cls)
        return SourceConfig(north_m=n, east_m=e, height_m=float(height), rate_g_s=rate), wind

    def episode_config(self, sources: np.ndarray, wind: np.ndarray) -> GasConfig:
        """The GasConfig of one pair's current plume (rows of the env's `_gas_sources`, `_gas_wind`)."""
        import dataclasses
        import math

        srcs = tuple(
            SourceConfig(north_m=float(s[0]), east_m=float(s[1]), height_m=float(s[3]), rate_g_s=float(s[4]))
            for s in sources
        )
        from_deg = math.degrees(math.atan2(-wind[1], -wind[0])) % 360.0
        w = dataclasses.replace(
            self.config.wind,
            speed_mps=float(wind[2]),
            from_deg=float(from_deg),
            stability=STABILITY_CLASSES[int(wind[9])],
        )
        return dataclasses.replace(self.config, sources=srcs, wind=w)

    # --- beams ------------------------------------------------------------------------------------

    def excess_ppm(self, sources: np.ndarray, wind: np.ndarray, n, e, u) -> np.ndarray:
        """Excess (ppm) at points (K, P) of plumes (K, S, 6) and winds (K, 10): `Plume.excess_ppm`'s model."""
        return gaussian_ppm(sources, wind, n, e, u, s0sq=self.s0sq, ppm_per_g_m3=self.ppm_per_g_m3)

    def excess_ppm_m(
        self, sources: np.ndarray, wind: np.ndarray, leader_vox: np.ndarray, follower_vox: np.ndarray
    ) -> np.ndarray:
        """(M,) excess path integral over background between the voxel centres, ppm*m (one plume per beam)."""
        a = (np.asarray(leader_vox, dtype=np.float64) + 0.5) * self.voxel_m
        b = (np.asarray(follower_vox, dtype=np.float64) + 0.5) * self.voxel_m

        def f(beam, n, e, u):
            return self.excess_ppm(sources[beam], wind[beam], n, e, u)

        v, _ = beam_excess_ppm_m(None, a, b, None, abs_tol_ppm_m=1e-3, rel_tol=1e-4, excess_fn=f)
        return v

    def block_of(self, leader_vox: np.ndarray) -> np.ndarray:
        """(M,) horizontal block (north-major) of the leader voxels in the gas excess map."""
        return block_index(leader_vox, self.shape, self.blocks)

    def frame(self, world_idx: np.ndarray, leader_vox: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """(M, 3) `frame_features` of leaders in worlds `world_idx` under winds (M, WIND_FIELDS)."""
        g = self.ground_top[world_idx, leader_vox[:, 0], leader_vox[:, 1]]
        return frame_features(wind[:, 0:2], leader_vox, g, self.shape)
