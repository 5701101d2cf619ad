"""Counter-based random numbers of the env: uniform draws from (stream key, episode, draw index).

No generator state is carried between calls: draw `d` of episode `e` of stream `k` is always the
same number, on every machine (SplitMix64, wrapping uint64 arithmetic). That is what lets pair i of
a batch seeded s behave exactly like a single env seeded s + i, lets a checkpoint store the streams
as two integer arrays, and lets any later axis (several pairs per world) take its own draw indices.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_EPISODE_MUL = np.uint64(0xD1B54A32D192ED03)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2^-53

DRAW_WORLD, DRAW_SPAWN = 0, 1
"""Draw indices used at a reset: which pool world, which spawn candidate."""
RESET_DRAWS = np.array([DRAW_WORLD, DRAW_SPAWN], dtype=np.uint64)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic; bit-exact on every machine)."""
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def uniform(keys: np.ndarray, episodes: np.ndarray, draw: int | np.ndarray) -> np.ndarray:
    """Uniform [0, 1) per (stream key, episode, draw index); keys and episodes uint64 (K,).

    `draw` an int: (K,); an array of draw indices: (K, len(draw)), all in one pass.
    """
    if not np.isscalar(draw):
        keys, episodes, draw = keys[:, None], episodes[:, None], np.asarray(draw, dtype=np.uint64)
    else:
        draw = np.uint64(draw)
    z = splitmix64(keys ^ splitmix64(episodes * _EPISODE_MUL + draw))
    return (z >> np.uint64(11)).astype(np.float64) * _TO_UNIT


def stream_keys(seed: int, count: int) -> np.ndarray:
    """(count,) uint64 stream keys: stream i of a batch seeded s is the stream of seed s + i."""
    base = np.uint64(int(seed) % (1 << 64))
    return splitmix64(np.arange(count, dtype=np.uint64) + base)
