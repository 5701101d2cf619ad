"""The bit-packed window build: 16-byte table rows copied onto overlapping 11-byte rows, in chunks.

The fast path writes each W-byte window row as a 16-byte item whose 16 - W zero bytes land on the next
row (or on the follower channel after the last row), relying on the copy running in row order and on
the follower channel being rewritten afterwards. These tests pin that the result equals the direct
slicing of `build_observation` for every pair (the last pair of the batch included, whose spill ends
closest to the buffer end), at several window sizes, spacings and world heights (uint32 and int64
column words), over chunk boundaries and through auto-resets and place().
"""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.env import windows as windows_mod
from lfscan_cli.env.batched import BatchedScanEnv
from lfscan_cli.env.observation import build_observation
from lfscan_cli.world.grid import WorldConfig
from tests.env.conftest import small_config

CASES = [
    # (window, spacing, world (n, e, u))
    (3, 1, (8, 8, 6)),
    (5, 2, (10, 9, 7)),
    (7, 3, (16, 16, 10)),
    (9, 4, (12, 14, 8)),
    (11, 3, (16, 16, 10)),
    (13, 6, (14, 14, 9)),
    (11, 3, (12, 12, 40)),  # padded column of 50 bits: int64 words
]


def _config(w, s, shape):
    world = WorldConfig(
        size_n_vox=shape[0], size_e_vox=shape[1], size_u_vox=shape[2], hill_height_vox=2.0, clear_top_vox=2
    )
    return small_config(world=world, window_vox=w, spacing_vox=s, max_steps=12)


def _place_turned(env, rows):
    """place() each pair of `rows` at its leader voxel with the next bearing where that is free."""
    for r in rows:
        lv = env.leader_vox[r].copy()
        for db in (1, 2, 3, 4, 5, 6, 7, 0):
            b = (int(env.bearing_idx[r]) + db) % 8
            fv = lv + env.pool.tables.formation[b]
            if (
                np.all((fv >= 0) & (fv < env.state.occupied.shape[1:]))
                and not env.state.occupied[r][tuple(fv)]
            ):
                env.place([r], lv, b)
                break


def _check(env):
    pure = build_observation(env.state, env.config)["map"]
    np.testing.assert_array_equal(env.obs["map"], pure)


@pytest.mark.parametrize(("w", "s", "shape"), CASES)
def test_window_rows_equal_direct_slicing(w, s, shape, monkeypatch) -> None:
    # A chunk of 3 pairs puts chunk boundaries inside the batch of 7 (and a short last chunk).
    monkeypatch.setattr(windows_mod, "WINDOW_CHUNK", 3)
    n = 7
    env = BatchedScanEnv(_config(w, s, shape), num_envs=n, seed=w)
    assert env._bit_windows is not None  # the path under test
    assert env._bit_windows.chunk == 3
    env.reset()
    _check(env)
    rng = np.random.default_rng(w)
    ended = 0
    for t in range(40):
        a = rng.integers(0, 8, size=n)
        a[rng.random(n) < 0.05] = 8
        env.step(a)
        ended += int(env.final_mask.sum())
        _check(env)
        if t % 9 == 4:
            rows = np.array([n - 1, 0])
            _place_turned(env, rows)
            _check(env)
    assert ended > 0  # auto-reset rows (the subset path) were written too


def test_window_rows_single_pair_and_whole_batch_chunk() -> None:
    for n in (1, 2):
        env = BatchedScanEnv(_config(11, 3, (16, 16, 10)), num_envs=n, seed=1)
        assert env._bit_windows.chunk == n
        env.reset()
        rng = np.random.default_rng(n)
        for _ in range(15):
            env.step(rng.integers(0, 9, size=n))
            _check(env)


def test_follower_channel_has_one_voxel_even_where_the_spill_lands() -> None:
    # Window 3, spacing 1: the follower voxel can be among the first 16 - 3 = 13 bytes of its channel,
    # which the last measured row's padding overwrites with zeros before the channel is rewritten.
    env = BatchedScanEnv(_config(3, 1, (8, 8, 6)), num_envs=5, seed=3)
    env.reset()
    seen = set()
    rng = np.random.default_rng(0)
    for _ in range(60):
        env.step(rng.integers(0, 8, size=5))
        f = env.obs["map"][:, 2].reshape(5, -1)
        assert (f.sum(axis=1) == 1).all()
        seen.update(np.flatnonzero(f.reshape(-1)) % 27)
    assert min(seen) < 13


def test_a_pair_that_does_not_move_keeps_its_window_and_gains_the_new_beam_voxels() -> None:
    # Orbits and blocked moves leave the leader (so the window) in place: the fast path then only adds
    # the step's new beam voxels to the measured channel. A full circle of orbits measures all around.
    from tests.env.conftest import flat_world

    env = BatchedScanEnv(small_config(max_steps=50), num_envs=3, seed=0, world=flat_world())
    env.reset()
    env.place([0, 1, 2], [[5, 5, 2], [6, 6, 3], [4, 7, 2]], [0, 3, 6])
    _check(env)
    before = env.obs["map"][:, 1].sum(axis=(1, 2, 3))
    for t in range(8):
        a = np.array([6, 7, 4 if t % 2 == 0 else 5])  # cw, ccw, up/down (the third pair moves)
        env.step(a)
        assert not env.final_mask.any()
        _check(env)
    after = env.obs["map"][:, 1].sum(axis=(1, 2, 3))
    assert (after[:2] > before[:2] + 8).all()
