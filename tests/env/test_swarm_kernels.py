"""SwarmScanEnv's compiled kernel (numba) and its numpy kernel give the same bits, step for step."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import actions as A
from lfscan_cli.env import swarm_kernels
from lfscan_cli.env.swarm import SwarmScanEnv
from lfscan_cli.errors import EnvError
from lfscan_cli.world.grid import WorldConfig
from tests.env.conftest import small_config

pytestmark = pytest.mark.skipif(not swarm_kernels.available(), reason="numba is not installed")


@pytest.mark.parametrize(
    ("pairs", "window", "height", "sorties"),
    # window >= 8: the compiled 8-byte row stores; height 40: int64 column words; 70: no words (bytes)
    [
        (1, 7, 10, 1),
        (2, 9, 10, 2),
        (3, 5, 10, 1),
        (4, 7, 40, 3),
        (2, 11, 12, 1),
        (3, 7, 70, 2),
    ],
)
def test_numba_and_numpy_kernels_agree(pairs: int, window: int, height: int, sorties: int) -> None:
    world = WorldConfig(size_n_vox=12, size_e_vox=12, size_u_vox=height, hill_height_vox=3.0, clear_top_vox=2)
    cfg = small_config(
        world=world,
        window_vox=window,
        spacing_vox=2,
        max_steps=18,
        separation_vox=3,
        campaign_sorties=sorties,
    )
    envs = [SwarmScanEnv(cfg, 5, pairs, seed=2, kernel=k) for k in ("numba", "numpy")]
    assert [e.kernel for e in envs] == ["numba", "numpy"]
    obs = [e.reset() for e in envs]
    rng = np.random.default_rng(pairs)
    blocks = ended = 0
    for t in range(90):
        for key in ("map", "vec"):
            np.testing.assert_array_equal(obs[0][key], obs[1][key], err_msg=f"{key} step {t}")
        a = rng.integers(0, 8, size=envs[0].num_envs)
        a[rng.random(len(a)) < 0.04] = A.RETURN
        out = [e.step(a) for e in envs]
        obs = [o[0] for o in out]
        for x, y in zip(out[0][1:], out[1][1:], strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {t}")
        s0, s1 = (e.pop_episode_stats() for e in envs)
        for k in s0:
            np.testing.assert_array_equal(s0[k], s1[k], err_msg=k)
        blocks += int(s0["separation_blocks"].sum())
        ended += len(s0["env_idx"])
        np.testing.assert_array_equal(envs[0].final_obs["map"], envs[1].final_obs["map"])
    assert ended > envs[0].num_envs
    assert pairs == 1 or blocks > 0  # the separation test ran and blocked


def test_a_snapshot_of_one_kernel_restores_into_the_other() -> None:
    cfg = small_config(max_steps=15, separation_vox=3)
    fast, slow = (SwarmScanEnv(cfg, 3, 2, seed=k, kernel=name) for k, name in ((1, "numba"), (2, "numpy")))
    fast.reset()
    slow.reset()
    rng = np.random.default_rng(0)
    for _ in range(9):
        fast.step(rng.integers(0, 8, size=6))
    slow.restore(fast.snapshot())
    for t in range(40):
        a = rng.integers(0, 9, size=6)
        for x, y in zip(fast.step(a)[1:], slow.step(a)[1:], strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {t}")
        for key in ("map", "vec"):
            np.testing.assert_array_equal(fast.obs[key], slow.obs[key], err_msg=f"{key} step {t}")


def test_the_kernel_choice_is_checked() -> None:
    with pytest.raises(EnvError, match="kernel must be one of"):
        SwarmScanEnv(small_config(), 1, 1, seed=0, kernel="cuda")
