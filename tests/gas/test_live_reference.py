"""benchmarks/live_gas_features.py's env reference is what the env shows the policy.

Cheap (about a second): a real BatchedScanEnv with an observing `[gas]` plume flies seeded random
actions; the reference the benchmark computes from the steps' voxel pairs alone (the flight's step
records) equals the env's own gas features at every decision, plume crossings included, so the
flight-vs-env numbers the benchmark prints compare against the env itself.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.env.actions import RETURN
from lfscan_cli.env.batched import BatchedScanEnv
from lfscan_cli.env.config import EnvConfig
from lfscan_cli.gas.config import gas_config_from_dict
from lfscan_cli.world import WorldConfig

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "live_gas_features.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("live_gas_features", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("seed", [3, 4])
def test_the_benchmarks_env_reference_is_the_envs_features(bench, seed) -> None:
    wc = WorldConfig(size_n_vox=16, size_e_vox=16, size_u_vox=8, voxel_m=4.0)
    gas = gas_config_from_dict(
        {
            "observe": True,
            "sources": [{"north_m": 30.0, "east_m": 8.0, "height_m": 6.0, "rate_g_s": 3.0}],
            "wind": {"from_deg": 270.0, "speed_mps": 3.0},
        }
    )
    cfg = EnvConfig(world=wc, max_steps=60, world_pool_size=1, gas=gas)
    env = BatchedScanEnv(cfg, num_envs=1, seed=seed)
    obs = env.reset()
    lay = env._layout["gas"]
    rng = np.random.default_rng(seed)
    seen, pairs = [obs["vec"][0, lay].copy()], []
    for _ in range(40):
        obs, _, term, trunc = env.step(np.array([rng.integers(0, RETURN)]))
        if term[0] or trunc[0]:
            break
        pairs.append((env.leader_vox[0].tolist(), env.follower_vox[0].tolist()))
        seen.append(obs["vec"][0, lay].copy())
    world = env.worlds[int(env.world_idx[0])]
    ref = bench.env_reference(world, cfg, gas, gas.wind, pairs, list(range(len(seen))), None)
    seen = np.array(seen)
    assert len(pairs) >= 10 and seen[:, 4].max() > 0.05  # beams through the plume
    np.testing.assert_allclose(ref, seen, atol=1e-6)
