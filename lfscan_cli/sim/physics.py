"""Copter physics: an ArduCopter-like position controller with speed and acceleration limits,
seeded wind gusts, battery drain, and the ground and obstacles of a voxel world.

Frame: local NED metres from the simulator's reference home (north_m, east_m, down_m), flat-earth.
Scalar math on Python floats: for 3-vectors at 50 Hz it is several times cheaper than numpy.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any

import numpy as np

G_M_S2 = 9.80665
Ned = tuple[float, float, float]
"""A point or velocity in the simulator frame: (north, east, down), metres or m/s."""


class Terrain:
    """Ground height and obstacles in the simulator frame.

    Without a world the ground is flat at `flat_ground_down_m`. With a world, the ground under a point
    is the top of the terrain column there (the occupied voxels connected to the grid floor), outside
    the grid the world's floor; any occupied voxel the vehicle enters is a collision.
    """

    def __init__(self, world: Any, world_offset_ned_m: tuple[float, float, float], flat_ground_down_m: float):
        self.world = world
        self.flat_ground_down_m = flat_ground_down_m
        # Simulator NED + offset = NED from the world's origin (the min corner of voxel (0, 0, 0)).
        self.offset = world_offset_ned_m
        if world is not None:
            occ = np.asarray(world.occupied, dtype=bool)
            self.occ = occ
            self.voxel_m = float(world.voxel_m)
            self.shape = occ.shape
            # Height of the terrain column: number of occupied voxels stacked from u = 0.
            free = ~occ
            has_free = free.any(axis=2)
            first_free = np.where(has_free, free.argmax(axis=2), occ.shape[2])
            self.column_top = first_free.astype(np.int64)
            # Down (sim frame) of the world floor.
            self.floor_down_m = -self.offset[2]

    def cell(self, north_m: float, east_m: float, down_m: float) -> tuple[int, int, int] | None:
        """Voxel index (n, e, u) of a point in the simulator frame, None outside the grid or no world."""
        if self.world is None:
            return None
        v = self.voxel_m
        i = math.floor((north_m + self.offset[0]) / v)
        j = math.floor((east_m + self.offset[1]) / v)
        k = math.floor((-(down_m + self.offset[2])) / v)
        if 0 <= i < self.shape[0] and 0 <= j < self.shape[1] and 0 <= k < self.shape[2]:
            return i, j, k
        return None

    def ground_down_m(self, north_m: float, east_m: float) -> float:
        """Down coordinate of the ground surface under (north_m, east_m)."""
        if self.world is None:
            return self.flat_ground_down_m
        v = self.voxel_m
        i = math.floor((north_m + self.offset[0]) / v)
        j = math.floor((east_m + self.offset[1]) / v)
        if 0 <= i < self.shape[0] and 0 <= j < self.shape[1]:
            return self.floor_down_m - float(self.column_top[i, j]) * v
        return self.floor_down_m

    def occupied(self, north_m: float, east_m: float, down_m: float) -> bool:
        """True when the point is inside an occupied voxel."""
        c = self.cell(north_m, east_m, down_m)
        return c is not None and bool(self.occ[c])


@dataclass
class Limits:
    """Controller limits in SI units (from the ArduCopter parameters)."""

    speed_m_s: float
    speed_up_m_s: float
    speed_down_m_s: float
    accel_m_s2: float
    accel_z_m_s2: float
    kp_xy: float = 1.0
    kp_z: float = 1.0


def sqrt_speed(dist_m: float, accel_m_s2: float, kp: float, vmax: float) -> float:
    """ArduPilot's square-root controller: the speed toward a target that can still stop on it."""
    if dist_m <= 0:
        return 0.0
    linear = accel_m_s2 / (kp * kp)
    if dist_m > linear:
        v = math.sqrt(2.0 * accel_m_s2 * (dist_m - linear / 2.0))
    else:
        v = kp * dist_m
    return min(v, vmax)


class Copter:
    """Truth state of one copter and its controller; all in the simulator frame (NED metres)."""

    def __init__(
        self, north_m: float, east_m: float, down_m: float, seed: int, gust_m_s: float, tau_s: float
    ):
        self.north_m, self.east_m, self.down_m = north_m, east_m, down_m
        # Velocity the controller flies (ground velocity is this plus the gust), m/s NED.
        self.vn_m_s = self.ve_m_s = self.vd_m_s = 0.0
        self.an_m_s2 = self.ae_m_s2 = self.ad_m_s2 = 0.0
        self.yaw_rad = 0.0
        self.roll_rad = self.pitch_rad = 0.0
        self.rng = random.Random(seed)
        self.gust_sigma_m_s = gust_m_s
        self.gust_tau_s = tau_s
        # Wind gust velocity, m/s NED.
        self.gust_n_m_s = self.gust_e_m_s = self.gust_d_m_s = 0.0

    # Short read-only names (north, east, down; velocity; gust), kept for the physics tests.
    n = property(lambda self: self.north_m)
    e = property(lambda self: self.east_m)
    d = property(lambda self: self.down_m)
    vn = property(lambda self: self.vn_m_s)
    ve = property(lambda self: self.ve_m_s)
    vd = property(lambda self: self.vd_m_s)
    gn = property(lambda self: self.gust_n_m_s)
    ge = property(lambda self: self.gust_e_m_s)
    gd = property(lambda self: self.gust_d_m_s)

    @property
    def position_ned_m(self) -> tuple[float, float, float]:
        """True position in the simulator frame, m NED."""
        return self.north_m, self.east_m, self.down_m

    def place(self, north_m: float, east_m: float, down_m: float) -> None:
        """Put the copter at a position (collision: back to where it was)."""
        self.north_m, self.east_m, self.down_m = north_m, east_m, down_m

    def _gust(self, dt: float, flying: bool) -> None:
        if not flying or self.gust_sigma_m_s <= 0:
            self.gust_n_m_s = self.gust_e_m_s = self.gust_d_m_s = 0.0
            return
        # Ornstein-Uhlenbeck process: stationary std gust_sigma, correlation time gust_tau.
        a = math.exp(-dt / self.gust_tau_s)
        b = self.gust_sigma_m_s * math.sqrt(1.0 - a * a)
        g = self.rng.gauss
        self.gust_n_m_s = a * self.gust_n_m_s + b * g(0.0, 1.0)
        self.gust_e_m_s = a * self.gust_e_m_s + b * g(0.0, 1.0)
        self.gust_d_m_s = a * self.gust_d_m_s + 0.3 * b * g(0.0, 1.0)

    def step(
        self,
        dt: float,
        lim: Limits,
        *,
        pos: tuple[float, float, float] | None,
        vel: tuple[float, float, float] | None,
        descend_m_s: float | None = None,
        yaw_target_rad: float | None = None,
        flying: bool = True,
    ) -> None:
        """Advance dt seconds toward a position target, a velocity target, or a descent.

        `pos` alone: fly to it. `vel` alone: track it. Both: fly to pos with vel as feed-forward.
        `descend_m_s`: hold pos horizontally (if given) and descend at that speed. None of them: stop.
        """
        kp_xy, kp_z = lim.kp_xy, lim.kp_z
        # Desired velocity from the square-root position controller.
        if pos is not None:
            en, ee = pos[0] - self.north_m, pos[1] - self.east_m
            dist = math.hypot(en, ee)
            vmax = lim.speed_m_s
            s = sqrt_speed(dist, lim.accel_m_s2, kp_xy, vmax)
            wn, we = (en / dist * s, ee / dist * s) if dist > 1e-9 else (0.0, 0.0)
            if vel is not None:
                # Feed-forward of a moving target (ArduPilot's pos+vel GUIDED target).
                wn, we = _clip2(wn + vel[0], we + vel[1], vmax)
            if descend_m_s is not None:
                wd = descend_m_s
            else:
                ed = pos[2] - self.down_m
                if ed > 0:
                    wd = sqrt_speed(ed, lim.accel_z_m_s2, kp_z, lim.speed_down_m_s)
                else:
                    wd = -sqrt_speed(-ed, lim.accel_z_m_s2, kp_z, lim.speed_up_m_s)
                if vel is not None:
                    wd = min(max(wd + vel[2], -lim.speed_up_m_s), lim.speed_down_m_s)
        elif vel is not None:
            wn, we = _clip2(vel[0], vel[1], lim.speed_m_s)
            wd = min(max(vel[2], -lim.speed_up_m_s), lim.speed_down_m_s)
        elif descend_m_s is not None:
            wn = we = 0.0
            wd = descend_m_s
        else:
            wn = we = wd = 0.0
        # Acceleration limits (the vehicle cannot change velocity faster).
        dn, de = wn - self.vn_m_s, we - self.ve_m_s
        dv = math.hypot(dn, de)
        amax = lim.accel_m_s2 * dt
        if dv > amax:
            dn, de = dn / dv * amax, de / dv * amax
        dd = wd - self.vd_m_s
        azmax = lim.accel_z_m_s2 * dt
        dd = min(max(dd, -azmax), azmax)
        self.an_m_s2, self.ae_m_s2, self.ad_m_s2 = dn / dt, de / dt, dd / dt
        self.vn_m_s += dn
        self.ve_m_s += de
        self.vd_m_s += dd
        self._gust(dt, flying)
        self.north_m += (self.vn_m_s + self.gust_n_m_s) * dt
        self.east_m += (self.ve_m_s + self.gust_e_m_s) * dt
        self.down_m += (self.vd_m_s + self.gust_d_m_s) * dt
        # Attitude follows the horizontal acceleration the controller asks for.
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd = self.an_m_s2 * cy + self.ae_m_s2 * sy
        a_right = -self.an_m_s2 * sy + self.ae_m_s2 * cy
        self.pitch_rad = -math.atan2(a_fwd, G_M_S2)
        self.roll_rad = math.atan2(a_right, G_M_S2)
        if yaw_target_rad is not None:
            err = (yaw_target_rad - self.yaw_rad + math.pi) % (2 * math.pi) - math.pi
            rate = math.radians(90.0) * dt
            self.yaw_rad = (self.yaw_rad + min(max(err, -rate), rate)) % (2 * math.pi)

    @property
    def velocity_ned(self) -> tuple[float, float, float]:
        """Ground velocity including gusts, m/s NED."""
        return self.vn_m_s + self.gust_n_m_s, self.ve_m_s + self.gust_e_m_s, self.vd_m_s + self.gust_d_m_s

    def stop_dead(self) -> None:
        """Zero velocity and acceleration (touchdown or collision)."""
        self.vn_m_s = self.ve_m_s = self.vd_m_s = 0.0
        self.an_m_s2 = self.ae_m_s2 = self.ad_m_s2 = 0.0
        self.gust_n_m_s = self.gust_e_m_s = self.gust_d_m_s = 0.0
        self.roll_rad = self.pitch_rad = 0.0


def _clip2(x: float, y: float, vmax: float) -> tuple[float, float]:
    m = math.hypot(x, y)
    if m > vmax > 0:
        return x / m * vmax, y / m * vmax
    return x, y


class Battery:
    """Charge used by hover current plus effort (acceleration, climb, speed); voltage sags with load."""

    def __init__(self, capacity_mah: float, cells: int, hover_current_a: float):
        self.capacity_mah = capacity_mah
        self.cells = cells
        self.hover_current_a = hover_current_a
        self.used_mah = 0.0
        self.energy_wh = 0.0
        self.current_a = 0.0
        self.voltage_v = 4.2 * cells

    def step(
        self, dt: float, armed: bool, flying: bool, accel_m_s2: float, climb_m_s: float, speed_m_s: float
    ) -> None:
        """Drain dt seconds of flight (or idle) into the pack."""
        if not armed:
            cur = 0.3
        elif not flying:
            cur = 0.2 * self.hover_current_a
        else:
            effort = 1.0 + 0.6 * accel_m_s2 / G_M_S2 + 0.08 * max(climb_m_s, 0.0) + 0.01 * speed_m_s
            cur = self.hover_current_a * effort
        self.current_a = cur
        self.used_mah += cur * dt / 3.6
        self.used_mah = min(self.used_mah, self.capacity_mah)
        rem = self.remaining_frac
        self.voltage_v = self.cells * (3.5 + 0.7 * rem) - 0.01 * cur
        self.energy_wh += self.voltage_v * cur * dt / 3600.0

    @property
    def remaining_frac(self) -> float:
        """Charge left, fraction of capacity (0..1)."""
        return max(0.0, 1.0 - self.used_mah / self.capacity_mah)

    def fail(self, capacity_after_frac: float) -> None:
        """Lose capacity: at most `capacity_after_frac` of nominal is left afterwards."""
        left = min(self.remaining_frac, capacity_after_frac)
        self.used_mah = self.capacity_mah * (1.0 - left)
