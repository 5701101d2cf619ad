"""The plume inside the scan environment (`[gas]` in a training config): a beam value per pair per step.

One GasConfig over the env's whole world pool: each source stands `height_m` above the ground of
its column in each world (so it is the same release in every world). Steady plume (the env has no
clock), background included; the beam is the exact integral between the two UAVs' voxel centres
(same kernel as flights), counted only where the env's own beam rule finds the line clear.
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.gas.beams import beam_excess_ppm_m
from lfscan_cli.gas.config import GasConfig
from lfscan_cli.gas.plume import Plume, _ground_up_m


class EnvPlume:
    """Beam readings for N pairs in a pool of worlds that share a shape and voxel edge."""

    def __init__(self, config: GasConfig, worlds) -> None:
        self.config = config
        self.voxel_m = float(worlds[0].voxel_m)
        self.plume = Plume(config)  # the grounds come per world, below
        self.ground_up_m = np.array(
            [[_ground_up_m(w, s.north_m, s.east_m) for s in config.sources] for w in worlds], dtype=np.float64
        )

    def excess_ppm_m(
        self, world_idx: np.ndarray, leader_vox: np.ndarray, follower_vox: np.ndarray
    ) -> np.ndarray:
        """(N,) excess path integral over background between the two voxel centres, ppm*m."""
        a = (np.asarray(leader_vox, dtype=np.float64) + 0.5) * self.voxel_m
        b = (np.asarray(follower_vox, dtype=np.float64) + 0.5) * self.voxel_m
        v, _ = beam_excess_ppm_m(
            self.plume, a, b, None, ground_up_m=self.ground_up_m[world_idx], abs_tol_ppm_m=1e-3, rel_tol=1e-4
        )
        return v

    def reading_ppm_m(self, world_idx, leader_vox, follower_vox) -> np.ndarray:
        """(N,) the whole path integral (background x length + excess), ppm*m."""
        a = np.asarray(leader_vox, dtype=np.float64)
        b = np.asarray(follower_vox, dtype=np.float64)
        length = np.linalg.norm(b - a, axis=1) * self.voxel_m
        return self.config.background_ppm * length + self.excess_ppm_m(world_idx, leader_vox, follower_vox)
