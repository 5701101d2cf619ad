"""The safety shield: exhaustive and property tests over random worlds, targets and actions."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from lfscan_cli.env.actions import NUM_ACTIONS, ORBIT_CCW, ORBIT_CW, RETURN
from lfscan_cli.errors import SafetyError
from lfscan_cli.flight.safety import (
    CheckedTarget,
    SafetyConfig,
    Shield,
    audit_tlog,
    segment_voxels,
    verify_checked,
)
from lfscan_cli.world import World


def _world(seed: int, shape=(8, 7, 6), density=0.2, voxel_m=2.0) -> World:
    rng = np.random.default_rng(seed)
    occ = rng.random(shape) < density
    return World(occupied=occ, voxel_m=voxel_m, origin_lla=(47.0, 8.0, 400.0))


def _slab_length(p0: np.ndarray, p1: np.ndarray, vox: np.ndarray, grow: float = 0.0) -> float:
    """Length (in t) of the part of segment p0->p1 inside the closed box of voxel `vox` grown by
    `grow` on every side (slab method); -1 if the segment misses the box."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for k in range(3):
        lo, hi = float(vox[k]) - grow, float(vox[k] + 1) + grow
        if d[k] == 0:
            if not (lo <= p0[k] <= hi):
                return -1.0
            continue
        with np.errstate(over="ignore"):
            a, b = (lo - p0[k]) / d[k], (hi - p0[k]) / d[k]
        a, b = min(a, b), max(a, b)
        t0, t1 = max(t0, a), min(t1, b)
    return t1 - t0 if t1 >= t0 else -1.0


def _dense_voxels(p0: np.ndarray, p1: np.ndarray, n: int = 4001) -> set[tuple[int, int, int]]:
    t = np.linspace(0.0, 1.0, n)
    pts = np.floor(p0[None, :] + t[:, None] * (p1 - p0)[None, :]).astype(np.int64)
    return {tuple(p) for p in pts.tolist()}


coord = st.floats(min_value=-1.0, max_value=9.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, coord)


@settings(max_examples=300, deadline=None)
@given(point, point)
def test_segment_voxels_covers_the_segment(a, b) -> None:
    p0, p1 = np.array(a), np.array(b)
    got = segment_voxels(p0, p1)
    got_set = {tuple(v) for v in got.tolist()}
    # Every voxel the segment passes through is listed (dense sampling finds them) ...
    assert _dense_voxels(p0, p1) <= got_set
    # ... and every listed voxel is touched by the segment (within the 1e-6 grazing tolerance).
    for v in got:
        assert _slab_length(p0, p1, v, grow=2e-6) >= 0, v
    assert len(got_set) == len(got)


def test_segment_voxels_grazing_cases() -> None:
    # Diagonal through a corner lists both side voxels; a run along a face lists both sides.
    s = {tuple(v) for v in segment_voxels(np.array([0.5, 0.5, 0.5]), np.array([1.5, 1.5, 0.5])).tolist()}
    assert {(0, 0, 0), (1, 1, 0), (0, 1, 0), (1, 0, 0)} <= s
    s = {tuple(v) for v in segment_voxels(np.array([0.5, 1.0, 0.5]), np.array([2.5, 1.0, 0.5])).tolist()}
    assert {(0, 0, 0), (0, 1, 0), (2, 0, 0), (2, 1, 0)} <= s
    # A generic axis-aligned move between centres touches only the two voxels.
    s = {tuple(v) for v in segment_voxels(np.array([0.5, 0.5, 0.5]), np.array([1.5, 0.5, 0.5])).tolist()}
    assert s == {(0, 0, 0), (1, 0, 0)}


def _independent_ok(world: World, shield: Shield, target, current) -> bool:
    """The shield's rules re-implemented by dense sampling (no shared code but the bounds)."""
    v = world.voxel_m
    n, e, d = target
    up = -d
    m = shield.margin_m + 0.05
    ext_n, ext_e = world.shape[0] * v, world.shape[1] * v
    if not (
        m <= n <= ext_n - m and m <= e <= ext_e - m and shield.min_up_m + 0.05 <= up <= shield.max_up_m - 0.05
    ):
        return False
    for dn in (-0.05, 0.05):
        for de in (-0.05, 0.05):
            for du in (-0.05, 0.05):
                vox = np.floor(np.array([n + dn, e + de, up + du]) / v).astype(int)
                if world.occupied[tuple(vox)]:
                    return False
    c = np.array([current[0], current[1], -current[2]]) / v
    t = np.array([n, e, up]) / v
    start = tuple(np.floor(c).astype(int))
    for vox in _dense_voxels(c, t, 6001):
        if vox == start:
            continue
        if not all(0 <= vox[k] < world.shape[k] for k in range(3)) or world.occupied[vox]:
            return False
    return True


@settings(max_examples=400, deadline=None)
# Found by hypothesis: a path along the face between two voxel columns (the shield refuses it).
@example(seed=23, target=(14.0, 5.0, -3.0), current=(14.0, 1.0, -1.0))
@given(
    st.integers(0, 50),
    st.tuples(st.floats(-3, 19), st.floats(-3, 17), st.floats(-14, 2)),
    st.tuples(st.floats(0.5, 15.5), st.floats(0.5, 13.5), st.floats(-11.5, -0.5)),
)
def test_check_agrees_with_dense_reference(seed, target, current) -> None:
    world = _world(seed)
    shield = Shield(world)
    expected = _independent_ok(world, shield, target, current)
    try:
        ct = shield.check(2, target, current)
    except SafetyError:
        got = False
    else:
        got = True
        assert ct.sysid == 2 and (ct.north_m, ct.east_m, ct.down_m) == tuple(float(x) for x in target)
        n, e, d = world.lla_to_ned(ct.lat_deg, ct.lon_deg, ct.alt_m)
        assert np.allclose([n, e, d], target, atol=1e-3)
    # Dense sampling can only miss a crossing that is shorter than its step, never invent one.
    if got:
        assert expected, f"shield let through {target} from {current}"
    else:
        assert not expected or _near_miss(world, target, current)


def _near_miss(world, target, current) -> bool:
    """The segment only grazes, or crosses for less than a sampling step, some voxel.

    Grazing includes running along a voxel face or edge: the shield counts the voxels on both sides
    (conservative), floor-based dense sampling only one, so the voxel's interior is what matters.
    """
    c = np.array([current[0], current[1], -current[2]]) / world.voxel_m
    t = np.array([target[0], target[1], -target[2]]) / world.voxel_m
    path = segment_voxels(c, t)
    return any(_slab_length(c, t, v, grow=-1e-6) < 2e-3 for v in path)


@pytest.mark.parametrize(
    "target",
    [
        (float("nan"), 5.0, -5.0),
        (0.5, 5.0, -5.0),  # inside the margin of the south face
        (5.0, 13.5, -5.0),  # east margin
        (5.0, 5.0, -1.0),  # below min altitude (one voxel)
        (5.0, 5.0, -11.5),  # above the grid top minus margin
        (-5.0, 5.0, -5.0),
        (500.0, 5.0, -5.0),
    ],
)
def test_targets_outside_the_volume_are_refused(target) -> None:
    world = World(occupied=np.zeros((8, 7, 6), dtype=bool), voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    shield = Shield(world)
    with pytest.raises(SafetyError):
        shield.check(1, target, (5.0, 5.0, -5.0))
    assert shield.refused == 1


def test_occupied_target_and_blocked_path_are_refused() -> None:
    occ = np.zeros((8, 8, 6), dtype=bool)
    occ[4, :, :4] = True  # a wall at north 8..10 m up to 8 m
    world = World(occupied=occ, voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    shield = Shield(world)
    with pytest.raises(SafetyError, match="occupied"):
        shield.check(1, (9.0, 5.0, -3.0), (5.0, 5.0, -3.0))
    with pytest.raises(SafetyError, match="path"):
        shield.check(1, (13.0, 5.0, -3.0), (5.0, 5.0, -3.0))
    # Over the wall is fine, and so is a target whose path only starts in an occupied voxel.
    shield.check(1, (13.0, 5.0, -9.0), (5.0, 5.0, -9.0))
    shield.check(1, (9.0, 5.0, -9.0), (9.0, 5.0, -7.0))


def test_checked_target_cannot_be_forged_and_must_be_fresh() -> None:
    with pytest.raises(SafetyError):
        CheckedTarget(1, 1.0, 1.0, -1.0, 47.0, 8.0, 401.0, None, time.time())
    with pytest.raises(SafetyError):
        verify_checked(object(), 1)
    world = World(occupied=np.zeros((8, 8, 6), dtype=bool), voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    ct = Shield(world).check(1, (5.0, 5.0, -5.0), (5.0, 5.0, -3.0))
    verify_checked(ct, 1)
    with pytest.raises(SafetyError, match="system 1 cannot be sent to system 2"):
        verify_checked(ct, 2)
    with pytest.raises(SafetyError, match="stale"):
        verify_checked(ct, 1, max_age_s=-1.0)


def _grazed(p0: np.ndarray, p1: np.ndarray) -> set[tuple[int, int, int]]:
    """Voxels whose closed box the segment touches (brute force over the bounding box)."""
    lo = np.floor(np.minimum(p0, p1)).astype(int) - 1
    hi = np.floor(np.maximum(p0, p1)).astype(int) + 1
    out = set()
    for i in range(lo[0], hi[0] + 1):
        for j in range(lo[1], hi[1] + 1):
            for k in range(lo[2], hi[2] + 1):
                if _slab_length(p0, p1, np.array([i, j, k]), grow=1e-7) >= 0:
                    out.add((i, j, k))
    return out


def _action_ok_reference(world: World, shield: Shield, leader, follower, bearing, spacing, action) -> bool:
    if action == RETURN:
        return True
    lp, fp, _ = shield.action_targets(leader, follower, bearing, spacing, action)
    for path in (lp, fp):
        for i in range(len(path) - 1):
            a, b = path[i], path[i + 1]
            if not (world.in_grid(a) and not world.occupied[tuple(a)]):
                return False
            if not (world.in_grid(b) and shield.flyable[tuple(b)]):
                return False
            for vox in _grazed(a + 0.5, b + 0.5):
                if not (all(0 <= vox[k] < world.shape[k] for k in range(3)) and not world.occupied[vox]):
                    return False
    return True


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 1000), st.integers(0, 7), st.integers(1, 3))
def test_action_mask_is_exact(seed, bearing, spacing) -> None:
    world = _world(seed, shape=(10, 10, 6), density=0.15)
    shield = Shield(world, SafetyConfig(geofence_margin_m=0.5))
    rng = np.random.default_rng(seed)
    leader = np.array([rng.integers(0, 10), rng.integers(0, 10), rng.integers(0, 6)])
    from lfscan_cli.world import formation_offset_vox

    dn, de = formation_offset_vox(bearing, spacing)
    follower = leader + np.array([int(dn), int(de), 0])
    mask = shield.action_mask(leader, follower, bearing, spacing)
    assert mask.shape == (NUM_ACTIONS,) and mask[RETURN]
    for a in range(NUM_ACTIONS):
        assert mask[a] == _action_ok_reference(world, shield, leader, follower, bearing, spacing, a), a


def test_action_mask_in_open_space_allows_all_and_edges_block() -> None:
    world = World(occupied=np.zeros((10, 10, 6), dtype=bool), voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    shield = Shield(world)
    leader, bearing, spacing = np.array([5, 5, 3]), 2, 2
    follower = leader + np.array([0, 2, 0])
    assert shield.action_mask(leader, follower, bearing, spacing).all()
    # Follower at the east edge: moving east would put it outside the grid.
    leader2 = np.array([5, 7, 3])
    mask = shield.action_mask(leader2, leader2 + np.array([0, 2, 0]), bearing, spacing)
    assert not mask[2] and mask[3]
    # Lowest layer is below min_up_m (one voxel): moving down from layer 1 is refused.
    leader3 = np.array([5, 5, 1])
    mask = shield.action_mask(leader3, leader3 + np.array([0, 2, 0]), bearing, spacing)
    assert not mask[5]
    # An obstacle on the clockwise arc blocks orbit_cw but not orbit_ccw.
    occ = np.zeros((10, 10, 6), dtype=bool)
    occ[4, 7, 3] = True  # on the clockwise arc from east (5, 7) to south-east (4, 6) of the leader at (5, 5)
    shield4 = Shield(World(occupied=occ, voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0)))
    mask = shield4.action_mask(leader, follower, bearing, spacing)
    assert not mask[ORBIT_CW] and mask[ORBIT_CCW]


def test_audit_tlog_counts_targets_outside(tmp_path) -> None:
    import pymap3d
    from pymavlink.dialects.v20 import ardupilotmega as mav

    occ = np.zeros((8, 8, 6), dtype=bool)
    occ[2, 2, 2] = True
    world = World(occupied=occ, voxel_m=2.0, origin_lla=(47.0, 8.0, 400.0))
    shield = Shield(world)
    out = tmp_path / "t.tlog"
    link = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    with open(out, "wb") as f:
        for i, ned in enumerate([(1.5, 1.5, -3.0), (7.0, 9.0, -6.0), (50.0, 5.0, -5.0), (5.0, 5.0, -5.0)]):
            lat, lon, alt = pymap3d.ned2geodetic(*ned, *world.origin_lla)
            msg = mav.MAVLink_set_position_target_global_int_message(
                0,
                1 + i % 2,
                1,
                5,
                3576,
                int(round(lat * 1e7)),
                int(round(lon * 1e7)),
                float(alt),
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
            f.write(int((1.8e9 + i) * 1e6).to_bytes(8, "big") + msg.pack(link))
    audit = audit_tlog(out, shield)
    assert audit.targets == 4 and audit.outside == 1 and audit.in_occupied == 1 and not audit.ok
    assert audit.by_sysid == {1: 2, 2: 2}
