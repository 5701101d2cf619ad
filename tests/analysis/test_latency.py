"""The latency estimate: known lags recovered, flags, real logs, files of every format mix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfscan_cli.analysis.latency import LatencyConfig, estimate_latency, latency_from_logs
from lfscan_cli.analysis.spline import NaturalCubicSpline
from lfscan_cli.errors import AnalysisError
from tests.logs.synth import T0_UNIX_S, make_pair, write_bin, write_pair_tlog

FAST = LatencyConfig(bootstrap_n=100)


def _speed(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=1)


@settings(max_examples=60, deadline=None)
@given(
    lag=st.floats(0.11, 2.5),  # above the coarsest sample interval (10 Hz): shorter lags are not "ok"
    seed=st.integers(0, 10_000),
    noise=st.floats(0.0, 0.03),
    jitter=st.floats(0.0, 0.015),
    rate=st.sampled_from([10.0, 14.0, 20.0]),
    start_offset=st.floats(-5.0, 5.0),
)
def test_known_lag_is_recovered_within_about_one_step(lag, seed, noise, jitter, rate, start_offset) -> None:
    p = make_pair(seed, lag, duration_s=80, rate_hz=rate, jitter_s=jitter, noise_m_s=noise,
                  follower_start_offset_s=start_offset)  # fmt: skip
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), FAST)
    # One 5 ms step of the sweep, plus 1 ms: with 3 % speed noise at 10 Hz the refined minimum
    # can land just past one step (seen: 5.07 ms off for a 1 s lag; 5.36 ms at most over 3,000 random
    # draws of these parameters).
    assert abs(r.latency_s - lag) <= 0.006
    assert r.following and not r.flat and not r.edge
    assert r.ci95_s[0] - 0.005 <= lag <= r.ci95_s[1] + 0.005
    assert r.mae_at_min < r.mae_at_zero


def test_mae_curve_matches_a_plain_loop() -> None:
    p = make_pair(1, 0.8, duration_s=30)
    cfg = LatencyConfig(bootstrap_n=0, max_shift_s=1.5, shift_step_s=0.01)
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), cfg)
    sl = NaturalCubicSpline(p.leader_t, _speed(p.leader_vel))
    sf = NaturalCubicSpline(p.follower_t, _speed(p.follower_vel))
    grid = r.grid_t_s
    slow = np.array([np.mean(np.abs(sl(grid) - sf(grid + s))) for s in r.shifts_s])
    np.testing.assert_allclose(r.mae, slow, rtol=1e-5, atol=1e-6)
    # a step that does not divide the grid takes the direct path and gives the same curve
    cfg2 = LatencyConfig(bootstrap_n=0, max_shift_s=1.5, shift_step_s=0.007)
    r2 = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), cfg2)
    assert abs(r2.latency_s - 0.8) < 0.005


def test_spline_matches_scipy() -> None:
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0, 10, 40))
    y = rng.normal(size=40)
    q = np.linspace(x[0], x[-1], 500)
    np.testing.assert_allclose(
        NaturalCubicSpline(x, y)(q), CubicSpline(x, y, bc_type="natural")(q), atol=1e-12
    )


def test_unrelated_speeds_are_flat() -> None:
    a = make_pair(1, 0.5, duration_s=80)
    b = make_pair(2, 0.5, duration_s=80)
    r = estimate_latency(a.leader_t, _speed(a.leader_vel), b.follower_t, _speed(b.follower_vel), FAST)
    assert not r.following and r.flat


def test_lag_beyond_the_sweep_is_an_edge() -> None:
    p = make_pair(4, 3.6, duration_s=80)
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), FAST)
    assert r.edge and not r.following
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel),
                         LatencyConfig(max_shift_s=5.0, bootstrap_n=50))  # fmt: skip
    assert abs(r.latency_s - 3.6) < 0.005 and not r.edge


def test_gap_in_the_follower_log_is_left_out() -> None:
    p = make_pair(5, 1.1, duration_s=90)
    keep = (p.follower_t < T0_UNIX_S + 30) | (p.follower_t > T0_UNIX_S + 45)
    # a 15 s hole: the spline across it is not compared (max_gap_s), so the estimate stays exact
    r = estimate_latency(
        p.leader_t, _speed(p.leader_vel), p.follower_t[keep], _speed(p.follower_vel[keep]), FAST
    )
    assert abs(r.latency_s - 1.1) < 0.005


def test_no_overlap_and_short_overlap_raise() -> None:
    p = make_pair(1, 0.5, duration_s=30)
    with pytest.raises(AnalysisError, match="do not overlap"):
        estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t + 100, _speed(p.follower_vel))
    with pytest.raises(AnalysisError, match="overlap"):
        estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t + 25, _speed(p.follower_vel))
    with pytest.raises(AnalysisError, match="at least 4"):
        estimate_latency(p.leader_t[:3], _speed(p.leader_vel)[:3], p.follower_t, _speed(p.follower_vel))


def test_one_tlog_with_both_vehicles(tmp_path: Path) -> None:
    p = make_pair(7, 1.3, duration_s=60)
    path = write_pair_tlog(tmp_path / "pair.tlog", p, sysids=(3, 5))
    r = latency_from_logs([path], config=FAST)
    assert abs(r.latency_s - 1.3) < 0.005 and r.following
    assert (r.leader_sysid, r.follower_sysid) == (3, 5)
    d = r.to_dict()
    for key in ("latency_s", "mae_at_min", "ci95_s", "flat", "edge", "overlap_s", "shifts_s", "mae",
                "leader_sysid", "follower_sysid", "update_interval_s"):  # fmt: skip
        assert key in d
    u = d["update_interval_s"]["leader"]
    assert u["message"] == "GLOBAL_POSITION_INT" and u["hz"] == pytest.approx(14, rel=0.02)
    assert u["median_s"] == pytest.approx(1 / 14, rel=0.05) and u["p95_s"] >= u["median_s"]
    # roles swapped by the user: the "follower" now leads, so no positive lag
    r2 = latency_from_logs([path], leader_sysid=5, follower_sysid=3, config=FAST)
    assert not r2.following


def test_bin_pair_and_mixed_pair(tmp_path: Path) -> None:
    p = make_pair(8, 0.7, duration_s=60)
    lb = write_bin(tmp_path / "l.bin", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S - 50)
    fb = write_bin(tmp_path / "f.bin", p.follower_t, p.follower_vel, sysid=2, boot_unix_s=T0_UNIX_S - 7)
    r = latency_from_logs([lb, fb], config=FAST)
    assert abs(r.latency_s - 0.7) < 0.005 and r.following
    assert r.leader["message"] == "XKF1" and r.follower_sysid == 2
    ft = write_pair_tlog(tmp_path / "f.tlog", p, sysids=(1, 2))
    r = latency_from_logs([lb, ft], follower_sysid=2, source="xkf1,gpi", config=FAST)
    assert abs(r.latency_s - 0.7) < 0.006 and r.follower["message"] == "GLOBAL_POSITION_INT"


def test_bin_without_gps_cannot_pair_with_unix_time(tmp_path: Path) -> None:
    p = make_pair(8, 0.7, duration_s=30)
    lb = write_bin(tmp_path / "l.bin", p.leader_t, p.leader_vel, sysid=1, boot_unix_s=T0_UNIX_S, gps=False)
    fb = write_bin(tmp_path / "f.bin", p.follower_t, p.follower_vel, sysid=2, boot_unix_s=T0_UNIX_S)
    with pytest.raises(AnalysisError, match="no GPS time"):
        latency_from_logs([lb, fb], config=FAST)


def test_macs_pair_is_not_a_confident_lag(real_logs: Path) -> None:
    s1 = real_logs / "macs_uavcybersim_s1_00000020.BIN"
    s2 = real_logs / "macs_uavcybersim_s2_00000019.BIN"
    for pair in ([s1, s2], [s2, s1]):
        r = latency_from_logs(pair)
        assert not r.following, r.to_dict()["verdict"]
        assert r.flat or r.edge
        assert r.overlap_s == pytest.approx(51.7, abs=0.5)
        assert r.update_interval_s["leader"]["hz"] == pytest.approx(10, rel=0.01)


def test_real_single_vehicle_logs_read_but_need_a_pair(real_logs: Path) -> None:
    with pytest.raises(AnalysisError, match="only one vehicle"):
        latency_from_logs([real_logs / "uavlogviewer_vtol.tlog"])
    with pytest.raises(AnalysisError, match="one vehicle"):
        latency_from_logs([real_logs / "flightcoach_real_pilot_0004.BIN"])


def test_negative_shifts_find_a_follower_ahead() -> None:
    p = make_pair(9, -0.4, duration_s=60)  # the "follower" moves 0.4 s before the leader
    cfg = LatencyConfig(min_shift_s=-1.0, max_shift_s=1.0, bootstrap_n=50)
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), cfg)
    assert abs(r.latency_s + 0.4) < 0.005 and not r.edge
    r0 = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), FAST)
    assert r0.edge and r0.latency_grid_s == 0.0 and not r0.following


def test_second_component_of_a_vehicle_is_not_interleaved(tmp_path: Path) -> None:
    from lfscan_cli.analysis.series import from_tlog
    from lfscan_cli.logs.tlog import read_tlog
    from lfscan_cli.logs.tlog_writer import TlogWriter

    p = tmp_path / "two_comps.tlog"
    with TlogWriter(p) as w:
        for i in range(40):
            t = T0_UNIX_S + i * 0.1
            w.send(t, w.mav(1, 1).global_position_int_encode(i, 0, 0, 0, 0, 100, 0, 0, 0), 1, 1)
            if i % 4 == 0:  # a companion relaying stale copies
                w.send(
                    t + 0.05, w.mav(1, 191).global_position_int_encode(i, 0, 0, 0, 0, -300, 0, 0, 0), 1, 191
                )
    v = from_tlog(read_tlog(p, types={"GLOBAL_POSITION_INT"}), 1, "gpi")
    assert v.t_s.size == 40 and (v.vel_ned_m_s[:, 0] == 1.0).all()


def test_a_lag_below_the_sample_interval_is_not_ok() -> None:
    # 10 Hz samples, a 40 ms lag: the minimum may be right, but the logs cannot back it.
    p = make_pair(3, 0.04, duration_s=80, rate_hz=10.0, jitter_s=0.0, noise_m_s=0.0)
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), FAST)
    assert not r.flat and not r.edge and abs(r.latency_s - 0.04) < 0.01
    assert not r.following and r.weak and "sample interval" in r.verdict and r.verdict != "ok"
    assert r.sample_interval_s == pytest.approx(0.1, abs=1e-6)


def test_a_short_overlap_is_not_ok() -> None:
    # 11 s of both vehicles (a take-off on one command): two bootstrap blocks decide nothing.
    p = make_pair(5, 0.6, duration_s=14.5, rate_hz=10.0)
    r = estimate_latency(p.leader_t, _speed(p.leader_vel), p.follower_t, _speed(p.follower_vel), FAST)
    assert r.n_blocks < 4 and not r.following
    assert r.verdict.startswith("not confident: only") and "blocks" in r.verdict


def test_stamps_that_claim_more_time_than_the_samples_fill_are_refused() -> None:
    # One leader sample days after the rest (a damaged stamp the reader did not catch): no 100 GiB grid.
    p = make_pair(6, 0.5, duration_s=60, rate_hz=10.0)
    lt = np.append(p.leader_t, p.leader_t[-1] + 12.7 * 86400)
    ft = np.append(p.follower_t, p.follower_t[-1] + 12.7 * 86400)
    lv = np.append(_speed(p.leader_vel), 1.0)
    fv = np.append(_speed(p.follower_vel), 1.0)
    with pytest.raises(AnalysisError, match="claim far more time"):
        estimate_latency(lt, lv, ft, fv, FAST)
