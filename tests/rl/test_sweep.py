"""The sweep on a tiny grid, on the local process pool and on a locally started Ray."""

from __future__ import annotations

import csv

import pytest

TINY_TOML = """
[world]
size_n_vox = 10
size_e_vox = 10
size_u_vox = 6
hill_height_vox = 1.0
building_density = 0.0
clear_top_vox = 2

[env]
window_vox = 5
spacing_vox = 2
max_steps = 30
world_pool_size = 4
coarse_blocks = [2, 2, 1]

[ppo]
rollout_steps = 16
minibatches = 2
update_epochs = 1

[network]
hidden = 16
conv_channels = [4, 8]

[train]
num_envs = 8
"""


@pytest.fixture
def tiny_toml(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY_TOML)
    return p


def _check(rows, n):
    assert len(rows) == n
    rewards = [r["reward_mean"] for r in rows]
    assert rewards == sorted(rewards, reverse=True)
    assert [r["best"] for r in rows] == [True] + [False] * (n - 1)
    assert {(r["gamma"], r["depth"]) for r in rows} == {(0.9, 1), (0.99, 1)}


@pytest.mark.slow
def test_sweep_local_cli(run_cli, tiny_toml, tmp_path) -> None:
    out = tmp_path / "sweep.csv"
    r = run_cli(
        "sweep",
        "--config",
        str(tiny_toml),
        "--gammas",
        "0.9,0.99",
        "--lrs",
        "1e-3",
        "--depths",
        "1",
        "--budget-episodes",
        "20",
        "--eval-episodes",
        "5",
        "--workers",
        "2",
        "--csv",
        str(out),
        "--json",
    )
    assert r.code == 0, r.err
    d = r.json()
    _check(d["results"], 2)
    assert d["best"] == d["results"][0]
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and rows[0]["best"] == "True"


@pytest.mark.slow
def test_sweep_ray_backend(run_cli, tiny_toml) -> None:
    pytest.importorskip("ray.tune")
    r = run_cli(
        "sweep",
        "--backend",
        "ray",
        "--config",
        str(tiny_toml),
        "--gammas",
        "0.9,0.99",
        "--lrs",
        "1e-3",
        "--depths",
        "1",
        "--budget-episodes",
        "20",
        "--eval-episodes",
        "5",
        "--workers",
        "2",
        "--json",
    )
    assert r.code == 0, r.err
    # Ray Tune's progress output must not leak into the JSON document on stdout.
    d = r.json()
    assert d["backend"] == "ray"
    _check(d["results"], 2)


def test_sweep_errors(run_cli) -> None:
    assert run_cli("sweep", "--backend", "slurm").code == 1
    r = run_cli("sweep", "--gammas", "0.9,x")
    assert r.code == 1 and "--gammas" in r.err
