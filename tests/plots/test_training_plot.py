"""The learning-curve figure from a training run's metrics.csv."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.errors import ConfigError
from lfscan_cli.plots.training import plot_training, read_metrics, smooth


def _write_run(folder, n=300):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    lines = ["episode,env_steps,reward,coverage,length,collisions,returned"]
    for i in range(1, n + 1):
        cov = min(0.9, i / n) * 0.8 + 0.05 * rng.random()
        lines.append(f"{i},{i * 100},{-20 + 60 * cov + rng.normal():.3f},{cov:.4f},100,0,1")
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    return folder


def test_smooth_is_trailing_mean() -> None:
    x = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(smooth(x, 2), [1.0, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(smooth(x, 1), x)


@pytest.mark.parametrize("ext", ["png", "svg", "pdf"])
def test_plot_training_writes_format_by_extension(tmp_path, ext) -> None:
    run = _write_run(tmp_path / "run")
    out = tmp_path / f"curve.{ext}"
    written = plot_training([run], out, smooth=20)
    assert written == [out]
    head = out.read_bytes()[:8]
    assert {"png": b"\x89PNG", "svg": b"<?xml", "pdf": b"%PDF"}[ext] in head


def test_plot_training_default_target_in_run(tmp_path) -> None:
    run = _write_run(tmp_path / "run")
    assert plot_training([run], None) == [run / "training.png"]


def test_plot_via_cli(run_cli, tmp_path) -> None:
    run = _write_run(tmp_path / "run")
    r = run_cli("plot", "training", str(run), "-o", str(tmp_path / "c.png"), "--json")
    assert r.code == 0, r.err
    assert r.json()["written"] == [str(tmp_path / "c.png")]


def test_missing_or_empty_metrics_are_errors(tmp_path) -> None:
    with pytest.raises(ConfigError):
        read_metrics(tmp_path)
    (tmp_path / "metrics.csv").write_text("episode,env_steps,reward,coverage\n")
    with pytest.raises(ConfigError, match="no finished episodes"):
        read_metrics(tmp_path)


@pytest.mark.parametrize("window", ["0", "-5"])
def test_plot_training_refuses_smooth_below_one(run_cli, tmp_path, window) -> None:
    run = _write_run(tmp_path / "run", n=20)
    r = run_cli("plot", "training", run, "--smooth", window)
    assert r.code == 1 and "--smooth" in r.err and "internal error" not in r.err
    assert not (run / "training.png").exists()
