"""Flight figures from a synthetic run folder (no flight needed)."""

from __future__ import annotations

import numpy as np
import pytest

from lfscan_cli.errors import ConfigError
from lfscan_cli.plots.flight import plot_coverage, plot_trajectory
from lfscan_cli.plots.style import FOLLOWER_COLOR, LEADER_COLOR, MEASURED_COLOR


def _pixels_of(png, hex_color: str, tol: float = 0.06) -> int:
    """How many pixels of `png` have (nearly) this colour: the drawn element is there, not just axes."""
    import matplotlib.image as mpimg
    from matplotlib.colors import to_rgb

    img = mpimg.imread(png)[..., :3]
    return int((np.abs(img - np.array(to_rgb(hex_color))).max(axis=2) < tol).sum())


@pytest.fixture
def run(tmp_path):
    occ = np.zeros((10, 12, 8), dtype=bool)
    occ[:, :, :2] = True
    occ[4:6, 4:6, 2:5] = True
    meas = np.zeros_like(occ)
    meas[2, 1:8, 3] = True
    t = np.linspace(0, 30, 300)
    lead = np.stack([5 + 10 * np.sin(t / 10), 3 + t, -(8 + np.sin(t))], axis=1)
    foll = lead + np.array([6.0, 0.0, 0.0])
    np.savez_compressed(
        tmp_path / "coverage.npz", measured=meas, occupied=occ, voxel_m=np.float64(2.0),
        origin_lla=np.array([47.0, 8.0, 400.0]), coverage=np.float64(meas.sum() / (~occ).sum()),
        leader_ned_m=lead, follower_ned_m=foll, leader_t_unix_s=t, follower_t_unix_s=t,
    )  # fmt: skip
    (tmp_path / "flight.tlog").write_bytes(b"")
    return tmp_path


def test_trajectory_and_coverage_figures(run, tmp_path) -> None:
    (p,) = plot_trajectory([run], None)
    assert p == run / "trajectory.png"
    assert _pixels_of(p, LEADER_COLOR) > 50 and _pixels_of(p, FOLLOWER_COLOR) > 50  # both paths drawn
    (q,) = plot_trajectory([run], tmp_path / "t.svg", terrain=False)
    assert q.suffix == ".svg" and b"<svg" in q.read_bytes()[:500]
    (c,) = plot_coverage([run], tmp_path / "out")
    assert c == tmp_path / "out" / "coverage.png"
    assert _pixels_of(c, MEASURED_COLOR) > 50 and _pixels_of(c, LEADER_COLOR) > 20


def test_figure_inputs_are_checked(tmp_path) -> None:
    with pytest.raises(ConfigError, match="coverage.npz"):
        plot_trajectory([tmp_path], None)
    (tmp_path / "coverage.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError):
        plot_coverage([tmp_path], None)


def test_plot_cli_draws_every_flight_figure_it_can(run_cli, run) -> None:
    r = run_cli("plot", "trajectory", run, "--no-terrain", "--json")
    assert r.code == 0, r.err
    assert r.json()["written"] == [str(run / "trajectory.png")]
    r = run_cli("plot", "coverage", run, "-o", run / "c.pdf")
    assert r.code == 0 and (run / "c.pdf").read_bytes()[:4] == b"%PDF"


def test_plot_run_draws_what_it_can_and_names_what_it_skips(run_cli, run) -> None:
    # The synthetic run has an empty tlog: no latency figure, but trajectory and coverage are drawn.
    r = run_cli("plot", run, "--json")
    assert r.code == 0, r.err
    doc = r.json()
    assert sorted(map(str, doc["written"])) == sorted(
        [str(run / "coverage.png"), str(run / "trajectory.png")]
    )
    assert [s["figure"] for s in doc["skipped"]] == ["latency"] and doc["skipped"][0]["reason"]


def test_plot_run_with_nothing_drawable_is_one_line_error(run_cli, tmp_path) -> None:
    (tmp_path / "flight.tlog").write_bytes(b"")
    r = run_cli("plot", tmp_path)
    assert r.code == 1 and len(r.err.strip().splitlines()) == 1 and "Traceback" not in r.err


def test_no_run_folder_title_unless_asked_and_one_follower_colour(run, tmp_path) -> None:
    from lfscan_cli.plots import latency, style

    (t,) = plot_trajectory([run], tmp_path / "t.svg")
    (c,) = plot_coverage([run], tmp_path / "c.svg")
    for f in (t, c):
        assert run.name not in f.read_text()
    plot_coverage([run], tmp_path / "titled.svg", title="Figure 9")
    assert "Figure 9" in (tmp_path / "titled.svg").read_text()
    # the same follower colour in the flight and latency figures, drawn in both SVGs
    assert latency.FOLLOWER_COLOR == style.FOLLOWER_COLOR
    assert style.FOLLOWER_COLOR.lower() in t.read_text().lower()
    assert style.LEADER_COLOR.lower() in c.read_text().lower()


def test_format_option_and_one_file_for_several_figures(run_cli, run, tmp_path) -> None:
    r = run_cli("plot", "trajectory", run, "--format", "pdf", "--json")
    assert r.code == 0, r.err
    assert r.json()["written"] == [str(run / "trajectory.pdf")]
    r = run_cli("plot", run, "-o", tmp_path / "all.png")
    assert r.code == 1 and "several figures" in r.err
    r = run_cli("plot", "coverage", run, "--format", "bmp")
    assert r.code == 1 and "unsupported figure format" in r.err
