"""Bresenham (single and batch) against a slow exact implementation; formation and orbit geometry."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lfscan_cli.world.geometry import (
    bresenham3d,
    bresenham3d_batch,
    formation_offset_vox,
    formation_offsets_table,
    line_is_clear,
    measured_line,
    measured_line_batch,
    orbit_arc_length_vox,
    orbit_arc_vox,
)


def slow_line(a, b) -> list[tuple[int, int, int]]:
    """The obvious definition: walk from the lexicographically smaller end, round i*d/L half up."""
    a, b = tuple(int(v) for v in a), tuple(int(v) for v in b)
    start, end = (b, a) if b < a else (a, b)
    d = [e - s for s, e in zip(start, end, strict=True)]
    n = max(abs(v) for v in d)
    pts = []
    for i in range(n + 1):
        p = []
        for s, dk in zip(start, d, strict=True):
            mag = Fraction(i * abs(dk), n) if n else Fraction(0)
            r = int(mag + Fraction(1, 2)) if mag.denominator != 1 else int(mag)  # round half up
            p.append(s + (r if dk >= 0 else -r))
        pts.append(tuple(p))
    return pts if start == a else pts[::-1]


coord = st.integers(-40, 40)
point = st.tuples(coord, coord, coord)


@settings(max_examples=300, deadline=None)
@given(point, point)
def test_single_matches_slow_and_properties(a, b) -> None:
    line = bresenham3d(a, b)
    assert line.dtype == np.int64 and line.shape[1] == 3
    assert [tuple(p) for p in line.tolist()] == slow_line(a, b)
    assert tuple(line[0]) == a and tuple(line[-1]) == b
    assert len(line) == max(abs(x - y) for x, y in zip(a, b, strict=True)) + 1
    steps = np.abs(np.diff(line, axis=0))
    assert (steps.max(axis=1, initial=1) == 1).all()  # 26-connected, one voxel per step
    np.testing.assert_array_equal(bresenham3d(b, a), line[::-1])  # exact symmetry


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(point, point), min_size=1, max_size=12))
def test_batch_matches_single(segs) -> None:
    a = np.array([s[0] for s in segs])
    b = np.array([s[1] for s in segs])
    idx, length = bresenham3d_batch(a, b)
    assert idx.shape == (len(segs), int(length.max()), 3)
    for m in range(len(segs)):
        single = bresenham3d(a[m], b[m])
        assert length[m] == len(single)
        np.testing.assert_array_equal(idx[m, : length[m]], single)
        assert (idx[m, length[m] :] == b[m]).all()  # padding repeats the end point


def test_all_octants_and_degenerate() -> None:
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sz in (-1, 1):
                b = (5 * sx, 3 * sy, 2 * sz)
                assert [tuple(p) for p in bresenham3d((0, 0, 0), b).tolist()] == slow_line((0, 0, 0), b)
    np.testing.assert_array_equal(bresenham3d((2, 3, 4), (2, 3, 4)), [[2, 3, 4]])
    assert bresenham3d_batch(np.zeros((0, 3)), np.zeros((0, 3)))[1].shape == (0,)


def test_formation_offsets() -> None:
    table = formation_offsets_table(3)
    np.testing.assert_array_equal(
        table[:, :2], [[3, 0], [2, 2], [0, 3], [-2, 2], [-3, 0], [-2, -2], [0, -3], [2, -2]]
    )
    assert (table[:, 2] == 0).all()
    dn, de = formation_offset_vox(np.array([0, 9]), 4)  # bearing wraps mod 8
    np.testing.assert_array_equal(dn, [4, 3])
    np.testing.assert_array_equal(de, [0, 3])
    assert formation_offsets_table(1)[1].tolist() == [1, 1, 0]  # diagonals at least one voxel


def test_orbit_arc_connects_formation_positions() -> None:
    leader = np.array([10, 10, 5])
    for s in (1, 2, 3, 5):
        table = formation_offsets_table(s)
        for b in range(8):
            for d in (1, -1):
                arc = orbit_arc_vox(leader, b, d, s)
                np.testing.assert_array_equal(arc[0], leader + table[b])
                np.testing.assert_array_equal(arc[-1], leader + table[(b + d) % 8])
                steps = np.abs(np.diff(arc, axis=0))
                assert (steps.max(axis=1) == 1).all() and (arc[:, 2] == 5).all()
                assert not (arc == leader).all(axis=1).any()
                r = np.hypot(*(arc - leader)[:, :2].T)
                assert r.min() >= s / np.sqrt(2) - 1.0 and r.max() <= s * np.sqrt(2) + 0.01
                assert np.pi / 4 * s * 0.8 < orbit_arc_length_vox(b, d, s) <= np.pi / 4 * s * np.sqrt(2)
    # Counter-clockwise from b is the reverse of clockwise from b-1.
    np.testing.assert_array_equal(orbit_arc_vox(leader, 3, -1, 3)[::-1], orbit_arc_vox(leader, 2, 1, 3))


def test_measurement_rule() -> None:
    occ = np.zeros((8, 8, 4), dtype=bool)
    occ[4, 4, 1] = True
    assert line_is_clear(occ, (0, 0, 1), (7, 0, 1))
    assert not line_is_clear(occ, (2, 4, 1), (6, 4, 1))  # through the obstacle
    assert not line_is_clear(occ, (5, 0, 1), (8, 0, 1))  # end outside the grid
    assert len(measured_line(occ, (2, 4, 1), (6, 4, 1))) == 0
    assert len(measured_line(occ, (0, 0, 0), (3, 3, 3))) == 4
    idx, clear = measured_line_batch(occ, np.array([[2, 4, 1], [0, 0, 0]]), np.array([[6, 4, 1], [3, 3, 3]]))
    assert clear.tolist() == [False, True] and idx.shape == (2, 5, 3)
