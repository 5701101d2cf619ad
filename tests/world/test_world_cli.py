"""`lfscan world generate` / `lfscan world info` through the CLI."""

from __future__ import annotations

import numpy as np

from lfscan_cli.world.grid import load_world
from tests.conftest import REPO_ROOT


def test_generate_then_info(run_cli, tmp_path) -> None:
    out = tmp_path / "w.npz"
    r = run_cli("world", "generate", "--seed", "7", "-o", out, "--json")
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["seed"] == 7 and doc["size_vox"] == [32, 32, 16] and out.exists()
    assert doc["digest"] == load_world(out).digest()
    r = run_cli("world", "info", out, "--json", "--png", tmp_path / "p.png")
    assert r.code == 0, r.err
    info = r.json()
    assert info["digest"] == doc["digest"]
    assert info["free_volume_m3"] == info["free_voxels"] * 64.0
    assert 0 < info["obstacle_fraction"] < 1
    assert len(info["height_preview"]) == 32 and all(len(row) == 32 for row in info["height_preview"])
    assert (tmp_path / "p.png").stat().st_size > 1000
    r = run_cli("world", "info", out)
    assert r.code == 0 and "obstacle fraction" in r.out and "top height per column" in r.out


def test_generate_options(run_cli, tmp_path) -> None:
    out = tmp_path / "small.npz"
    r = run_cli(
        "world",
        "generate",
        "--seed",
        "1",
        "-o",
        out,
        "--size",
        "12x10x8",
        "--voxel-m",
        "2",
        "--origin",
        "10.5,20.25,100",
        "--json",
    )
    assert r.code == 0, r.err
    w = load_world(out)
    assert w.shape == (12, 10, 8) and w.voxel_m == 2.0 and w.origin_lla == (10.5, 20.25, 100.0)


def test_bad_input_is_one_line(run_cli, tmp_path) -> None:
    for args in (
        ("world", "generate", "--size", "3x3", "-o", tmp_path / "x.npz"),
        ("world", "generate", "--size", "2x2x2", "-o", tmp_path / "x.npz"),
        ("world", "generate", "--origin", "1,2", "-o", tmp_path / "x.npz"),
        ("world", "info", tmp_path / "missing.npz"),
    ):
        r = run_cli(*args)
        assert r.code == 1 and r.err.startswith("lfscan: error:") and len(r.err.strip().splitlines()) == 1, (
            args
        )
    bad = tmp_path / "bad.npz"
    np.savez(bad, occupied=np.zeros((4, 4, 4), np.uint8), voxel_m=4.0, origin_lla=np.zeros(3))
    r = run_cli("world", "info", bad)
    assert r.code == 1 and "bool" in r.err


def test_example_world_is_the_seed_7_world(run_cli) -> None:
    r = run_cli("world", "info", REPO_ROOT / "examples" / "world.npz", "--json")
    assert r.code == 0
    assert r.json()["digest"].startswith("27c8f7057f6609b1")


def test_generate_from_config_with_override(run_cli, tmp_path) -> None:
    cfg = tmp_path / "w.toml"
    cfg.write_text("[world]\nsize_n_vox = 10\nsize_e_vox = 12\nsize_u_vox = 8\nvoxel_m = 3.0\n")
    r = run_cli("world", "generate", "--config", cfg, "--voxel-m", "5", "-o", tmp_path / "a.npz", "--json")
    assert r.code == 0, r.err
    assert r.json()["size_vox"] == [10, 12, 8] and r.json()["voxel_m"] == 5.0
    cfg.write_text("[world]\nno_such = 1\n")
    r = run_cli("world", "generate", "--config", cfg, "-o", tmp_path / "b.npz")
    assert r.code == 1 and "no_such" in r.err


def test_png_needs_a_figure_extension(run_cli, tmp_path) -> None:
    world = tmp_path / "w.npz"
    assert run_cli("world", "generate", "--seed", "1", "-o", world).code == 0
    for name in ("map.jpgz", "map"):
        r = run_cli("world", "info", world, "--png", tmp_path / name)
        assert r.code == 1 and r.err.startswith("lfscan: error:") and "internal" not in r.err, r.err
        assert len(r.err.strip().splitlines()) == 1
    assert not list(tmp_path.glob("map*"))  # nothing written under another name
    r = run_cli("world", "info", world, "--png", tmp_path / "map.svg", "--json")
    assert r.code == 0 and r.json()["png"] == str(tmp_path / "map.svg") and (tmp_path / "map.svg").exists()


def test_nan_option_is_refused(run_cli, tmp_path) -> None:
    r = run_cli("world", "generate", "--hill-height-vox", "nan", "-o", tmp_path / "w.npz")
    assert r.code == 1 and "finite" in r.err and not (tmp_path / "w.npz").exists()
