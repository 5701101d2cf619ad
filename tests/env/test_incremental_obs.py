"""step() updates parts of the observation incrementally; it must equal a full rewrite, byte for byte.

Incremental per step: the follower voxel (old one cleared), the windows of pairs whose leader did not
move (only the step's new beam voxels added), and the coarse-map entries of the blocks of new beam
voxels. A full rewrite (`_write_obs(None)`, what reset() does) recomputes everything from the state.
"""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env.batched import BatchedScanEnv
from lfscan_cli.env.config import EnvConfig
from tests.env.conftest import small_config


@pytest.mark.parametrize(
    "cfg",
    [
        small_config(max_steps=30),
        small_config(max_steps=30, coarse_blocks=(0, 0, 0)),
        small_config(max_steps=30, window_vox=15, spacing_vox=4),  # byte-gather windows
        EnvConfig(world_pool_size=3, max_steps=60),
    ],
    ids=["small", "no-coarse", "byte-windows", "default-world"],
)
def test_step_observation_equals_a_full_rewrite(cfg) -> None:
    n = 9
    env = BatchedScanEnv(cfg, num_envs=n, seed=4)
    env.reset()
    rng = np.random.default_rng(1)
    static = 0
    for t in range(80):
        a = rng.integers(0, 8, size=n)
        a[rng.random(n) < 0.03] = 8
        before = env.leader_vox.copy()
        obs = env.step(a)[0]
        static += int(((env.leader_vox == before).all(axis=1) & ~env.final_mask).sum())
        got = {k: v.copy() for k, v in obs.items()}
        env._write_obs(None)  # full rewrite from the state
        np.testing.assert_array_equal(got["map"], env.obs["map"], err_msg=f"step {t}")
        np.testing.assert_array_equal(got["vec"], env.obs["vec"], err_msg=f"step {t}")
        if t % 11 == 3:  # place() in between, as scripted scenarios do
            env.place([0], env.leader_vox[0].copy(), env.bearing_idx[0])
    assert static > 20  # the unmoved-window path ran
