"""Figures 2 and 3: files written where asked, in the asked format, with something drawn."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.errors import ConfigError
from lfscan_cli.plots.latency import plot_latency
from tests.logs.synth import make_pair, write_pair_tlog


@pytest.fixture(scope="module")
def pair_tlog(tmp_path_factory) -> Path:
    return write_pair_tlog(tmp_path_factory.mktemp("lp") / "pair.tlog", make_pair(21, 1.2, duration_s=40))


def _ink(png: Path) -> float:
    import matplotlib.image as mpimg

    img = mpimg.imread(png)[..., :3]
    return float((img.mean(axis=2) < 0.9).mean())


def test_png_next_to_the_input(pair_tlog: Path) -> None:
    written = plot_latency([pair_tlog], None)
    assert [p.name for p in written] == ["latency_mae.png", "latency_speed.png"]
    for p in written:
        assert p.parent == pair_tlog.parent and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert 0.01 < _ink(p) < 0.5  # drawn, not blank, not a solid block


def test_svg_and_pdf_by_extension(pair_tlog: Path, tmp_path: Path) -> None:
    svg = plot_latency([pair_tlog], tmp_path / "lag.svg")
    assert [p.name for p in svg] == ["lag_mae.svg", "lag_speed.svg"]
    assert b"<svg" in svg[0].read_bytes()[:500]
    pdf = plot_latency([pair_tlog], tmp_path / "out" / "lag.pdf")
    assert pdf[0].read_bytes()[:4] == b"%PDF"
    folder = plot_latency([pair_tlog], tmp_path / "figs")
    assert folder[0] == tmp_path / "figs" / "latency_mae.png"
    with pytest.raises(ConfigError):
        plot_latency([pair_tlog], tmp_path / "lag.bmp")


def test_plot_command(run_cli, pair_tlog: Path, tmp_path: Path) -> None:
    r = run_cli("plot", "latency", pair_tlog, "-o", tmp_path / "x.png", "--json")
    assert r.code == 0, r.err
    assert sorted(Path(p).name for p in r.json()["written"]) == ["x_mae.png", "x_speed.png"]


def test_precomputed_result_is_drawn_and_figures_are_closed(pair_tlog: Path, tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs

    res = latency_from_logs([pair_tlog], config=LatencyConfig(bootstrap_n=50))
    before = set(plt.get_fignums())
    plot_latency([pair_tlog], tmp_path, result=res)
    assert set(plt.get_fignums()) == before  # figures closed
    assert abs(res.latency_s - 1.2) < 0.005
    assert np.isfinite(res.ci95_s).all()


def test_auto_window_finds_the_manoeuvres() -> None:
    from lfscan_cli.plots.latency import auto_window

    t = np.arange(0.0, 200.0, 0.05)
    v = np.where((t > 120) & (t < 150), 2 + np.sin(t * 3), 0.1)
    lo, hi = auto_window(t, v, 30.0)
    assert hi - lo == pytest.approx(30.0) and 118 <= lo <= 122
    short = np.arange(0.0, 40.0, 0.1)
    assert auto_window(short, np.sin(short), 30.0) == (0.0, pytest.approx(39.9))


def test_speed_window_and_title_options(pair_tlog: Path, tmp_path: Path) -> None:
    mae, speed = plot_latency([pair_tlog], tmp_path / "w.svg", from_s=5, to_s=15)
    text = speed.read_text()
    assert "pair.tlog" not in text and "pair.tlog" not in mae.read_text()  # no file-name title
    plot_latency([pair_tlog], tmp_path / "t.svg", title="Figure 3")
    assert "Figure 3" in (tmp_path / "t_speed.svg").read_text()
    with pytest.raises(ConfigError, match="--from-s"):
        plot_latency([pair_tlog], tmp_path / "bad.png", from_s=10, to_s=5)
    with pytest.raises(ConfigError, match="outside"):
        plot_latency([pair_tlog], tmp_path / "bad.png", from_s=500, to_s=600)
