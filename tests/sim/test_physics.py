"""The copter model on its own: limits of the position controller, seeded gusts, battery drain."""

from __future__ import annotations

import math

import pytest

from lfscan_cli.sim.physics import Battery, Copter, Limits, sqrt_speed

LIM = Limits(speed_m_s=5.0, speed_up_m_s=2.5, speed_down_m_s=1.5, accel_m_s2=2.5, accel_z_m_s2=1.0)
DT = 0.02


def _fly(c: Copter, target, seconds: float, lim: Limits = LIM):
    peak_v = peak_a = peak_up = peak_down = 0.0
    prev = (c.vn, c.ve)
    for _ in range(int(seconds / DT)):
        c.step(DT, lim, pos=target, vel=None, flying=True)
        peak_v = max(peak_v, math.hypot(c.vn, c.ve))
        peak_a = max(peak_a, math.hypot(c.vn - prev[0], c.ve - prev[1]) / DT)
        peak_up = max(peak_up, -c.vd)
        peak_down = max(peak_down, c.vd)
        prev = (c.vn, c.ve)
    return peak_v, peak_a, peak_up, peak_down


def test_position_controller_respects_speed_and_acceleration_limits() -> None:
    c = Copter(0.0, 0.0, -10.0, seed=1, gust_m_s=0.0, tau_s=2.0)
    peak_v, peak_a, peak_up, _ = _fly(c, (60.0, 80.0, -30.0), 60.0)
    assert peak_v == pytest.approx(LIM.speed_m_s, rel=0.02)
    assert peak_a <= LIM.accel_m_s2 * 1.001
    assert peak_up == pytest.approx(LIM.speed_up_m_s, rel=0.02)
    assert (c.n, c.e, c.d) == pytest.approx((60.0, 80.0, -30.0), abs=0.05)
    # Descending is limited separately (WPNAV_SPEED_DN).
    _, _, _, peak_down = _fly(c, (60.0, 80.0, -5.0), 40.0)
    assert peak_down == pytest.approx(LIM.speed_down_m_s, rel=0.02)


def test_square_root_controller_stops_without_overshoot() -> None:
    c = Copter(0.0, 0.0, -10.0, seed=1, gust_m_s=0.0, tau_s=2.0)
    max_n = 0.0
    for _ in range(int(20 / DT)):
        c.step(DT, LIM, pos=(30.0, 0.0, -10.0), vel=None)
        max_n = max(max_n, c.n)
    assert max_n < 30.0 + 0.2 and c.n == pytest.approx(30.0, abs=0.02)
    assert sqrt_speed(0.0, 2.5, 1.0, 5.0) == 0.0
    assert sqrt_speed(1e6, 2.5, 1.0, 5.0) == 5.0


def test_velocity_target_is_tracked_within_limits() -> None:
    c = Copter(0.0, 0.0, -10.0, seed=1, gust_m_s=0.0, tau_s=2.0)
    for _ in range(int(5 / DT)):
        c.step(DT, LIM, pos=None, vel=(3.0, -9.0, -9.0))
    assert math.hypot(c.vn, c.ve) == pytest.approx(5.0, rel=1e-6)  # clipped to WPNAV_SPEED
    assert c.vn / c.ve == pytest.approx(3.0 / -9.0)  # direction kept
    assert c.vd == pytest.approx(-LIM.speed_up_m_s)


def test_gusts_are_seeded_and_of_the_configured_size() -> None:
    def hover(seed: int) -> list[float]:
        c = Copter(0.0, 0.0, -10.0, seed=seed, gust_m_s=0.5, tau_s=1.0)
        out = []
        for _ in range(int(120 / DT)):
            c.step(DT, LIM, pos=(0.0, 0.0, -10.0), vel=None, flying=True)
            out.append(c.gn)
        return out

    a, b, other = hover(3), hover(3), hover(4)
    assert a == b and a != other
    std = math.sqrt(sum(x * x for x in a) / len(a))
    assert std == pytest.approx(0.5, rel=0.3)
    # No gusts on the ground.
    c = Copter(0.0, 0.0, 0.0, seed=3, gust_m_s=0.5, tau_s=1.0)
    c.step(DT, LIM, pos=None, vel=None, flying=False)
    assert (c.gn, c.ge, c.gd) == (0.0, 0.0, 0.0)


def test_battery_drains_with_time_and_effort() -> None:
    hover, hard, idle = Battery(5000, 4, 15.0), Battery(5000, 4, 15.0), Battery(5000, 4, 15.0)
    for _ in range(int(60 / DT)):
        hover.step(DT, True, True, 0.0, 0.0, 0.0)
        hard.step(DT, True, True, 5.0, 2.5, 5.0)
        idle.step(DT, False, False, 0.0, 0.0, 0.0)
    assert hover.used_mah == pytest.approx(15.0 * 60 / 3.6, rel=1e-6)  # 15 A for a minute
    assert hard.used_mah > 1.3 * hover.used_mah
    assert idle.used_mah < 0.05 * hover.used_mah
    assert hard.voltage_v < hover.voltage_v < idle.voltage_v <= 16.8
    hover.fail(0.2)
    assert hover.remaining_frac == pytest.approx(0.2)
