"""The observation windows' obstacle and measured channels: the bit-word builder and the byte fallback.

The window gather is the env's hot spot: a byte gather of W x W rows from arrays that do not fit in
the cache is slow. So each padded (n, e) column is also packed into one word (bit u set = occupied /
measured; the pool's `column_bits`, the env's measured words here); a window is then W x W words,
shifted by the window's lowest u and expanded to bytes through a lookup table of all W-bit patterns
(small, cache resident). uint32 words while the padded column fits (half the memory traffic of
int64). Each table row is the W bytes of a pattern plus zero padding to 16 bytes: np.take copies
16-byte items with a fixed-size copy, W-byte items with a memmove each (2-3x slower).

The obstacle and measured channels of a pair are 2 W^2 rows of W bytes, row r at byte r * W of the
pair. Seen as 16-byte items at stride W, each row written carries 16 - W zero bytes into the next
row, which the copy (in row order) overwrites next; the last row's spill lands in the follower
channel, which the env rewrites afterwards (and 16 - W <= W^3 keeps the last pair's spill inside the
buffer; np.ndarray checks that). Windows wider than 13 or columns taller than 63 voxels use
`ByteWindows`, a plain byte gather through strided window views.

Rows are pairs; `rows` index the env's pairs and, by default, their measured maps alike. Several pairs
sharing one map (the swarm env) give `maps` (how many measured maps) and `map_rows` (each row's map).
"""

from __future__ import annotations

import numpy as np

from lfscan_cli.env.pool import WorldPool

WINDOW_CHUNK = 128
"""Pairs per chunk of the window build, so its temporaries stay in the core's cache (for all 1024
pairs at once they are 6 MB, and step time grows with the traffic)."""
_V16 = np.dtype((np.void, 16))  # alignment 1, so it may sit at any byte offset of the map buffer


def row_words(words: np.ndarray, w: int) -> np.ndarray:
    """View of flat column words: item q is the W words q..q+W-1 (one window row) as one void item.

    Gathering whole rows as items copies each with one fixed-size copy, about twice as fast as
    fancy indexing a (W, W) block view (which loops over the block's rows per pair).
    """
    isz = words.itemsize
    view = np.ndarray(
        shape=(words.size - w + 1,), dtype=np.dtype((np.void, w * isz)), buffer=words, strides=(isz,)
    )
    view.setflags(write=False)  # items overlap
    return view


class BitWindows:
    """Measured column words of N pairs and the builder of their windows from words."""

    def __init__(
        self,
        pool: WorldPool,
        window_vox: int,
        obs_map: np.ndarray,
        chunk: int | None = None,
        *,
        maps: int | None = None,
    ) -> None:
        assert pool.column_bits is not None
        n = obs_map.shape[0]
        n_maps = n if maps is None else maps
        w = self.window_vox = window_vox
        xp, yp, zp = pool.padded_shape
        self._zp = zp
        self._ncol = xp * yp
        bd = self.dtype = pool.column_bits.dtype.type
        self._bit_of_u = np.ones(1, dtype=bd) << np.arange(zp, dtype=bd)
        self._pool_rows = row_words(pool.column_bits, w)
        self._row_step = np.arange(w, dtype=np.int64) * yp  # column step from one window row to the next
        pat = np.arange(1 << w, dtype=np.int64)
        lut16 = np.zeros((1 << w, 16), dtype=np.uint8)
        lut16[:, :w] = (pat[:, None] >> np.arange(w)[None, :]) & 1
        self._lut16 = lut16.view(_V16).reshape(-1)
        self._pattern_mask = np.array((1 << w) - 1, dtype=bd)
        self.measured_words = np.zeros((n_maps, xp, yp), dtype=bd)
        """(maps, Xp, Yp) bit u set where the map's padded column is measured."""
        self._words_flat = self.measured_words.reshape(-1)
        self._meas_rows = row_words(self._words_flat, w)
        self._env_base = np.arange(n_maps, dtype=np.int64) * self._ncol
        c = self.chunk = min(n, chunk if chunk is not None else WINDOW_CHUNK)
        self._idx = np.empty((c, 2, w * w), dtype=np.int64)
        self._rows16 = np.empty((c, 2 * w * w), dtype=_V16)
        self._dst = np.ndarray(
            shape=(n, 2 * w * w), dtype=_V16, buffer=obs_map, offset=0, strides=(obs_map.strides[0], w)
        )

    def clear(self, rows: np.ndarray) -> None:
        """No voxel measured in the pairs `rows`."""
        self.measured_words[rows] = 0

    def mark(self, hit: np.ndarray) -> None:
        """Set the measured bits of the voxels at flat offsets `hit` of the env's padded maps.

        Beam lines are horizontal, so the new voxels of one pair lie in distinct columns (no two
        `|=` of one call hit one word).
        """
        col = hit // self._zp
        self._words_flat[col] |= self._bit_of_u[hit - col * self._zp]

    def mark_shared(self, hit: np.ndarray) -> None:
        """`mark` for voxels of several pairs in one map (two may share a column word: or-ed unbuffered)."""
        col = hit // self._zp
        np.bitwise_or.at(self._words_flat, col, self._bit_of_u[hit - col * self._zp])

    def set_maps(self, maps: np.ndarray, measured_padded: np.ndarray) -> None:
        """Words of the maps `maps` from their padded measured voxels (len(maps), Xp, Yp, Zp) bool."""
        self.measured_words[maps] = (measured_padded.astype(self.dtype) * self._bit_of_u).sum(
            axis=3, dtype=self.dtype
        )

    def build(
        self,
        rows: np.ndarray,
        start: np.ndarray,
        world_idx: np.ndarray,
        *,
        all_rows: bool,
        map_rows: np.ndarray | None = None,
    ) -> None:
        """Obstacle and measured channels of `rows` into obs["map"], in cache-sized chunks.

        `start` (len(rows),) is the padded flat offset (within a pair's grid) of each window's min
        corner; `all_rows` says `rows` is every pair in order (one contiguous copy per chunk);
        `map_rows` the measured map of each row (default: `rows`).
        """
        k = len(rows)
        gi_occ, gi_meas, u0 = self._corner_words(rows if map_rows is None else map_rows, start, world_idx)
        c = self.chunk
        for s in range(0, k, c):
            e = min(s + c, k)
            idx = self._patterns(gi_occ[s:e], gi_meas[s:e], u0[s:e], self._idx[: e - s])
            # Into a contiguous buffer (np.take writes a strided `out` through a temporary anyway),
            # then one strided copy in row order onto the overlapping 16-byte rows of each pair.
            rows16 = self._rows16[: e - s]
            np.take(self._lut16, idx.reshape(e - s, -1), out=rows16, mode="clip")
            if all_rows:
                np.copyto(self._dst[s:e], rows16)
            else:
                self._dst[rows[s:e]] = rows16

    def windows(self, rows: np.ndarray, start: np.ndarray, world_idx: np.ndarray) -> np.ndarray:
        """(len(rows), 2, W^3) uint8 obstacle and measured windows of `rows` (a fresh array)."""
        k = len(rows)
        w = self.window_vox
        idx = self._patterns(
            *self._corner_words(rows, start, world_idx), np.empty((k, 2, w * w), dtype=np.int64)
        )
        rows16 = np.take(self._lut16, idx.reshape(k, -1), mode="clip")
        return rows16.view(np.uint8).reshape(k, 2, w * w, 16)[..., :w].reshape(k, 2, -1)

    def _corner_words(
        self, rows: np.ndarray, start: np.ndarray, world_idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corner column of each window in the obstacle and measured word views, and its lowest u.

        Row (i, j) of a window is bits u0..u0+W-1 of the word of column (corner + i, corner + j).
        """
        col = start // self._zp  # padded column n * Yp + e of the window corner
        u0 = (start - col * self._zp).astype(self.dtype)[:, None]
        return world_idx * self._ncol + col, self._env_base[rows] + col, u0

    def _patterns(self, gi_occ, gi_meas, u0, out: np.ndarray) -> np.ndarray:
        """Into `out` (k, 2, W^2) int64: the W-bit pattern of each window row, obstacle then measured.

        int64, so np.take uses the patterns as they are instead of converting them first.
        """
        k = len(gi_occ)
        bd = self.dtype
        occ_w = self._pool_rows[gi_occ[:, None] + self._row_step].view(bd).reshape(k, -1)
        meas_w = self._meas_rows[gi_meas[:, None] + self._row_step].view(bd).reshape(k, -1)
        for c, words in enumerate((occ_w, meas_w)):  # in place: these are fresh gathers
            np.right_shift(words, u0, out=words)
            np.bitwise_and(words, self._pattern_mask, out=out[:, c])
        return out


class ByteWindows:
    """The obstacle and measured windows by byte gather through strided views (no bit words)."""

    def __init__(self, pool: WorldPool, window_vox: int, measured_flat: np.ndarray, num_envs: int) -> None:
        w = window_vox
        s0, s1 = int(pool.strides[0]), int(pool.strides[1])
        span = (w - 1) * (s0 + s1 + 1) + 1
        p = pool.padded_size
        self._pool = pool
        self._meas_windows = np.lib.stride_tricks.as_strided(
            measured_flat.view(np.uint8),
            shape=(num_envs * p - span + 1, w, w, w),
            strides=(1, s0, s1, 1),
            writeable=False,
        )
        self._env_base = np.arange(num_envs, dtype=np.int64) * p

    def windows(
        self, rows: np.ndarray, start: np.ndarray, world_idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle and measured windows (len(rows), W, W, W) uint8 of `rows` (`start` as BitWindows')."""
        occ = self._pool.occupied_windows[world_idx * self._pool.padded_size + start]
        return occ, self._meas_windows[self._env_base[rows] + start]
