"""Worlds: determinism (golden digests), frames, files and their errors."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from lfscan_cli.errors import WorldError
from lfscan_cli.world.grid import World, WorldConfig, generate_world, load_world, save_world

# Pinned digests: a change here means worlds differ from the ones every earlier run trained on.
GOLDEN = {
    (7, None): "27c8f7057f6609b1940f319c3940502930ba672fcd10f99ba5cb7b175a504064",
    (0, None): "559087f3654503253c32125c9a536bba03cea26cfcca620d59c75263214b312c",
    (123, (20, 24, 10)): "245ef3469851495b16b24584f5de3a4d6a0dfda866a9cffab7db3d9069cea235",
}


@pytest.mark.parametrize("seed,size", list(GOLDEN))
def test_generation_is_pinned(seed, size) -> None:
    cfg = (
        WorldConfig()
        if size is None
        else WorldConfig(size_n_vox=size[0], size_e_vox=size[1], size_u_vox=size[2])
    )
    assert generate_world(cfg, seed).digest() == GOLDEN[(seed, size)]


def test_same_seed_same_world_other_seed_differs() -> None:
    cfg = WorldConfig()
    a, b, c = generate_world(cfg, 5), generate_world(cfg, 5), generate_world(cfg, 6)
    np.testing.assert_array_equal(a.occupied, b.occupied)
    assert not np.array_equal(a.occupied, c.occupied)


def test_world_structure() -> None:
    cfg = WorldConfig()
    w = generate_world(cfg, 3)
    assert w.shape == (32, 32, 16) and w.occupied.dtype == bool
    assert w.occupied[:, :, 0].all()  # ground everywhere
    assert not w.occupied[:, :, -cfg.clear_top_vox :].any()  # flyable top layers
    assert 0.05 < w.obstacle_fraction < 0.5
    top = w.ground_top_vox()
    assert top.shape == (32, 32) and top.min() >= 1
    for n, e in [(0, 0), (10, 20), (31, 31)]:
        col = w.occupied[n, e]
        assert not col[top[n, e] :].any() and col[top[n, e] - 1]
    flat = generate_world(WorldConfig(hill_height_vox=0, tree_density=0, building_density=0), 1)
    assert (flat.ground_top_vox() == 1).all()
    assert flat.free_count == 32 * 32 * 15 and flat.free_volume_m3 == 32 * 32 * 15 * 64.0


def test_frames_round_trip() -> None:
    w = generate_world(WorldConfig(), 1)
    idx = np.array([[0, 0, 0], [3, 4, 5], [31, 31, 15]])
    n, e, d = w.voxel_center_ned(idx)
    np.testing.assert_allclose(n, [2.0, 14.0, 126.0])
    np.testing.assert_allclose(e, [2.0, 18.0, 126.0])
    np.testing.assert_allclose(d, [-2.0, -22.0, -62.0])
    np.testing.assert_array_equal(w.ned_to_voxel(n, e, d), idx)
    lat, lon, alt = w.voxel_to_lla(idx)
    assert lat[1] > lat[0] and lon[1] > lon[0] and alt[1] == pytest.approx(488.0 + 22.0, abs=1e-3)
    np.testing.assert_array_equal(w.lla_to_voxel(lat, lon, alt), idx)
    out = w.ned_to_voxel(-1.0, 200.0, 10.0)
    assert out.tolist() == [-1, 50, -3] and not w.in_grid(out)
    assert w.in_grid(idx).all() and not w.is_free(np.array([0, 0, 0]))


def test_save_load_round_trip(tmp_path) -> None:
    w = generate_world(WorldConfig(origin_lat_deg=-33.9, origin_lon_deg=151.2, origin_alt_m=12.5), 2)
    p = save_world(w, tmp_path / "sub" / "w.npz")
    back = load_world(p)
    assert back.digest() == w.digest() and back.origin_lla == (-33.9, 151.2, 12.5)


def _write(path, **arrays) -> None:
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    "arrays,msg",
    [
        ({"voxel_m": np.float64(4), "origin_lla": np.zeros(3)}, "lacks occupied"),
        (
            {"occupied": np.zeros((4, 4, 4), np.uint8), "voxel_m": np.float64(4), "origin_lla": np.zeros(3)},
            "must be bool",
        ),
        ({"occupied": np.zeros((4, 4), bool), "voxel_m": np.float64(4), "origin_lla": np.zeros(3)}, "3-D"),
        (
            {"occupied": np.zeros((4, 4, 4), bool), "voxel_m": np.float64(-1), "origin_lla": np.zeros(3)},
            "voxel_m",
        ),
        (
            {"occupied": np.zeros((4, 4, 4), bool), "voxel_m": np.zeros(2), "origin_lla": np.zeros(3)},
            "voxel_m",
        ),
        (
            {"occupied": np.zeros((4, 4, 4), bool), "voxel_m": np.float64(4), "origin_lla": np.zeros(2)},
            "origin_lla",
        ),
        (
            {
                "occupied": np.zeros((4, 4, 4), bool),
                "voxel_m": np.float64(4),
                "origin_lla": np.array([99.0, 0, 0]),
            },
            "range",
        ),
    ],
)
def test_malformed_files(tmp_path, arrays, msg) -> None:
    p = tmp_path / "bad.npz"
    _write(p, **arrays)
    with pytest.raises(WorldError, match=msg) as ei:
        load_world(p)
    assert "\n" not in str(ei.value)


def test_unreadable_files(tmp_path) -> None:
    with pytest.raises(WorldError, match="not found"):
        load_world(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file")
    with pytest.raises(WorldError, match="not a readable"):
        load_world(junk)
    obj = tmp_path / "pickle.npz"
    np.savez(obj, occupied=np.array([object()], dtype=object), voxel_m=4.0, origin_lla=np.zeros(3))
    with pytest.raises(WorldError):
        load_world(obj)
    trunc = tmp_path / "trunc.npz"
    save_world(generate_world(WorldConfig(), 0), trunc)
    trunc.write_bytes(trunc.read_bytes()[:200])
    with pytest.raises(WorldError):
        load_world(trunc)
    with zipfile.ZipFile(tmp_path / "empty.npz", "w"):
        pass
    with pytest.raises(WorldError, match="lacks"):
        load_world(tmp_path / "empty.npz")


def test_invalid_config_and_world() -> None:
    with pytest.raises(ValueError):
        WorldConfig(size_u_vox=3)
    with pytest.raises(ValueError):
        WorldConfig(tree_height_vox=(3, 2))
    with pytest.raises(WorldError):
        generate_world(WorldConfig(), -1)
    with pytest.raises(WorldError):
        World(occupied=np.zeros((2, 2, 2), dtype=np.int8), voxel_m=1.0)


@pytest.mark.parametrize(
    "field", ["hill_height_vox", "hill_scale_vox", "tree_density", "voxel_m", "origin_alt_m"]
)
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_config_numbers_are_refused(field, value) -> None:
    with pytest.raises(ValueError, match=field):
        WorldConfig(**{field: value})


def test_random_bytes_are_not_a_npz_and_say_so(tmp_path) -> None:
    p = tmp_path / "random.npz"
    p.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(WorldError, match="not a zip archive") as ei:
        load_world(p)
    assert "pickle" not in str(ei.value)


def test_a_world_too_large_to_hold_is_refused_before_allocating() -> None:
    with pytest.raises(ValueError, match="voxels is more than"):
        WorldConfig(size_n_vox=1024, size_e_vox=1024, size_u_vox=1024)
    WorldConfig(size_n_vox=1024, size_e_vox=1024, size_u_vox=64)  # the largest that fits


def test_too_few_layers_message_gives_the_numbers() -> None:
    with pytest.raises(ValueError, match=r"ground_base_vox \(1\) \+ clear_top_vox \(3\).*size_u_vox \(4\)"):
        WorldConfig(size_u_vox=4)
