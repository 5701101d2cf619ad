"""The safety shield: the only way a position target reaches a vehicle.

A target leaves lfscan only as a `CheckedTarget`, and only `Shield.check()` makes one (the link
refuses anything else, see `VehicleLink.send_target`). `check()` refuses (SafetyError, nothing sent)
a target that

- is not a finite point,
- lies outside the mission volume: the world's grid shrunk by the geofence margin horizontally, and
  between the altitude bounds vertically,
- lies in an occupied voxel, or
- cannot be reached on a straight line from the vehicle's current position without passing through an
  occupied voxel or leaving the grid (the voxel the vehicle is in now is not held against it).

`Shield.action_mask()` applies the same rules at the voxel level to the nine actions of the scan
environment (leader and follower targets, the follower's orbit arc) before the policy's choice is
flown. `audit_tlog()` replays a flight's tlog (pymavlink) and reports any position target outside the
mission volume or in an occupied voxel: the tests run it over every fault flight.

Frames: local NED metres from the world origin (min corner of voxel (0, 0, 0)); `up_m = -down_m`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from lfscan_cli.config import check, setting
from lfscan_cli.env.actions import (
    ACTION_BEARING_STEP,
    ACTION_DELTA_VOX,
    NUM_ACTIONS,
    ORBIT_CCW,
    ORBIT_CW,
    RETURN,
)
from lfscan_cli.errors import FlightError, SafetyError
from lfscan_cli.world import World, formation_offset_vox, orbit_arc_vox

_TOKEN = object()  # only this module can make a CheckedTarget
SEND_TOL_M = 0.05
"""How much stricter than the audit the shield is when sending, metres (covers wire rounding)."""


@dataclass
class SafetyConfig:
    """Mission-volume bounds the shield enforces on every target."""

    TABLE: ClassVar[str] = "safety"

    geofence_margin_m: float = setting(1.0, ge=0.0, le=10_000.0)
    """Targets stay at least this far inside the grid's north/east faces, metres."""
    min_up_m: float | None = setting(None, ge=-10_000.0, le=100_000.0)
    """Lowest allowed target height above the world origin, metres; None = one voxel."""
    max_up_m: float | None = setting(None, ge=-10_000.0, le=100_000.0)
    """Highest allowed target height above the world origin, metres; None = grid top minus the margin."""
    max_target_age_s: float = setting(2.0, ge=0.01, le=10.0)
    """A checked target older than this is refused by the link (its path check is stale), seconds."""

    def __post_init__(self) -> None:
        check(self)

    def validate(self) -> None:
        """Check again (after fields were assigned); ConfigError naming the key and its range."""
        check(self)


@dataclass(frozen=True)
class CheckedTarget:
    """A position target that passed the shield for one vehicle: NED from the world origin and WGS84 (alt AMSL)."""

    sysid: int
    north_m: float
    east_m: float
    down_m: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_m_s: tuple[float, float, float] | None
    """Velocity feed-forward (north, east, down) m/s, or None for a position-only target."""
    t_check_unix_s: float
    max_age_s: float = 2.0
    """The link refuses to send this target once it is older than this (SafetyConfig.max_target_age_s)."""
    _token: object = field(repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        if self._token is not _TOKEN:
            raise SafetyError("a CheckedTarget can only be made by the safety shield")


def verify_checked(target: object, sysid: int, max_age_s: float | None = None) -> None:
    """Raise SafetyError unless `target` is a fresh CheckedTarget made by the shield for `sysid`."""
    if not isinstance(target, CheckedTarget) or target._token is not _TOKEN:
        raise SafetyError("refusing to send a position target that the safety shield did not check")
    if target.sysid != sysid:
        raise SafetyError(f"target checked for system {target.sysid} cannot be sent to system {sysid}")
    if time.time() - target.t_check_unix_s > (target.max_age_s if max_age_s is None else max_age_s):
        raise SafetyError(f"target checked {time.time() - target.t_check_unix_s:.1f} s ago is stale")


def segment_voxels(p0_vox: np.ndarray, p1_vox: np.ndarray, eps_vox: float = 1e-6) -> np.ndarray:
    """(K, 3) int64: every voxel the segment p0 -> p1 passes through or touches, roughly in order.

    Points are in continuous voxel units (voxel (i, j, k) spans [i, i+1) x [j, j+1) x [k, k+1)).
    The segment is cut at every crossing of an integer plane; every cut point and every piece's
    midpoint is floored together with its 8 neighbours at +-`eps_vox` per axis. So a voxel the segment
    goes through is listed, and so is one it only grazes (runs along a face, crosses an edge or a
    corner, within `eps_vox`): conservative, as a vehicle squeezing diagonally between two
    obstacles that touch at a corner should be refused.
    """
    p0 = np.asarray(p0_vox, dtype=np.float64).reshape(3)
    p1 = np.asarray(p1_vox, dtype=np.float64).reshape(3)
    d = p1 - p0
    ts = [np.array([0.0, 1.0])]
    for k in range(3):
        if d[k] != 0.0:
            lo, hi = sorted((p0[k], p1[k]))
            planes = np.arange(math.floor(lo) + 1, math.ceil(hi), dtype=np.float64)
            if planes.size:
                ts.append((planes - p0[k]) / d[k])
    t = np.unique(np.clip(np.concatenate(ts), 0.0, 1.0))
    mids = 0.5 * (t[:-1] + t[1:])
    # Interleave cut points and midpoints so the result follows the segment.
    samples = np.empty(len(t) + len(mids))
    samples[0::2] = t
    samples[1::2] = mids
    pts = p0[None, :] + samples[:, None] * d[None, :]
    corners = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=np.float64)
    cand = np.floor(pts[:, None, :] + eps_vox * corners[None, :, :]).astype(np.int64).reshape(-1, 3)
    _, first = np.unique(cand, axis=0, return_index=True)
    return cand[np.sort(first)]


class Shield:
    """Checks targets against the mission volume of one world (see the module docstring)."""

    def __init__(self, world: World, config: SafetyConfig | None = None) -> None:
        self.world = world
        self.config = config or SafetyConfig()
        c = self.config
        c.validate()
        v = world.voxel_m
        nx, ny, nz = world.shape
        if c.geofence_margin_m < 0:
            raise SafetyError("geofence_margin_m must be >= 0")
        self.margin_m = float(c.geofence_margin_m)
        self.min_up_m = float(v if c.min_up_m is None else c.min_up_m)
        self.max_up_m = float(nz * v - self.margin_m if c.max_up_m is None else c.max_up_m)
        self.extent_m = (nx * v, ny * v, nz * v)
        if self.min_up_m >= self.max_up_m:
            raise SafetyError(f"altitude bounds leave no room: {self.min_up_m:g} m .. {self.max_up_m:g} m")
        if 2 * self.margin_m >= min(nx, ny) * v:
            raise SafetyError(
                f"geofence margin {self.margin_m:g} m leaves no room in a {nx * v:g} x {ny * v:g} m grid"
            )
        # Voxel-level flyable mask: free, and its centre inside the bounds (used by action_mask).
        n_c, e_c, d_c = world.voxel_center_ned(np.indices(world.shape).transpose(1, 2, 3, 0))
        self.flyable = ~world.occupied & self._inside(n_c, e_c, -d_c)
        self.checked = 0
        self.refused = 0

    # --- points and paths -------------------------------------------------------------------

    def _inside(self, north_m, east_m, up_m, tol_m: float = 0.0):
        m = self.margin_m + tol_m
        en, ee, _ = self.extent_m
        return (
            (north_m >= m)
            & (north_m <= en - m)
            & (east_m >= m)
            & (east_m <= ee - m)
            & (up_m >= self.min_up_m + tol_m)
            & (up_m <= self.max_up_m - tol_m)
        )

    def violation(
        self,
        target_ned: tuple[float, float, float],
        current_ned: tuple[float, float, float] | None,
        tol_m: float = 0.0,
    ) -> str | None:
        """Why the target is refused (one line), or None if it may be sent.

        `tol_m` > 0 makes the check stricter by that much: the point must be that far inside the
        bounds and every point within `tol_m` of it (per axis) must be in a free voxel. The shield
        sends with `SEND_TOL_M` so that the 1e-7 degree rounding of a target on the wire can never
        move it across a bound that `audit_tlog` (tolerance 0) checks.
        """
        n, e, d = (float(x) for x in target_ned)
        if not all(math.isfinite(x) for x in (n, e, d)):
            return "target is not a finite point"
        up = -d
        if not bool(self._inside(n, e, up, tol_m)):
            return (
                f"target N {n:.1f} E {e:.1f} up {up:.1f} m is outside the mission volume "
                f"(N/E {self.margin_m:g}..{self.extent_m[0] - self.margin_m:g}/{self.extent_m[1] - self.margin_m:g} m, "
                f"up {self.min_up_m:g}..{self.max_up_m:g} m)"
            )
        v = self.world.voxel_m
        corners = np.array(
            [[sn, se, su] for sn in (-1, 1) for se in (-1, 1) for su in (-1, 1)], dtype=np.float64
        )
        pts = np.array([n, e, d])[None, :] + tol_m * corners
        vox = self.world.ned_to_voxel(pts[:, 0], pts[:, 1], pts[:, 2])
        free = self.world.is_free(vox)
        if not bool(free.all()):
            bad = tuple(int(x) for x in vox[~free][0])
            return f"target N {n:.1f} E {e:.1f} up {up:.1f} m is in (or within {tol_m:g} m of) occupied voxel {bad}"
        if current_ned is not None:
            cn, ce, cd = (float(x) for x in current_ned)
            if not all(math.isfinite(x) for x in (cn, ce, cd)):
                return "current position unknown: cannot check the path"
            path = segment_voxels(np.array([cn / v, ce / v, -cd / v]), np.array([n / v, e / v, up / v]))
            start = self.world.ned_to_voxel(cn, ce, cd)
            rest = path[np.any(path != start[None, :], axis=1)]
            if rest.size and not bool(self.world.is_free(rest).all()):
                bad = rest[~self.world.is_free(rest)][0]
                return f"straight path to the target crosses occupied or out-of-grid voxel {tuple(int(x) for x in bad)}"
        return None

    def check(
        self,
        sysid: int,
        target_ned: tuple[float, float, float],
        current_ned: tuple[float, float, float] | None,
        vel_ned_m_s: tuple[float, float, float] | None = None,
    ) -> CheckedTarget:
        """A CheckedTarget for vehicle `sysid`, or SafetyError naming the rule the target breaks.

        `current_ned` is the vehicle's position now (for the straight-path check); None skips the
        path check and is only for targets whose path was checked at the voxel level already.
        """
        import pymap3d

        self.checked += 1
        why = self.violation(target_ned, current_ned, SEND_TOL_M)
        if why is None and vel_ned_m_s is not None and not all(math.isfinite(float(x)) for x in vel_ned_m_s):
            why = "velocity feed-forward is not finite"
        if why is not None:
            self.refused += 1
            raise SafetyError(f"system {sysid}: {why}")
        n, e, d = (float(x) for x in target_ned)
        lat0, lon0, alt0 = self.world.origin_lla
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, lat0, lon0, alt0)
        vel = None if vel_ned_m_s is None else tuple(float(x) for x in vel_ned_m_s)
        return CheckedTarget(
            sysid=int(sysid),
            north_m=n,
            east_m=e,
            down_m=d,
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_m=float(alt),
            vel_ned_m_s=vel,  # type: ignore[arg-type]
            t_check_unix_s=time.time(),
            max_age_s=float(self.config.max_target_age_s),
            _token=_TOKEN,
        )

    def contains_lla(self, lat_deg: float, lon_deg: float, alt_m: float) -> bool:
        """Whether a geodetic point (alt AMSL) lies in the mission volume and in a free voxel."""
        n, e, d = self.world.lla_to_ned(lat_deg, lon_deg, alt_m)
        return self.violation((float(n), float(e), float(d)), None) is None

    # --- actions ------------------------------------------------------------------------------

    def voxel_path_ok(self, a_vox: np.ndarray, b_vox: np.ndarray) -> bool:
        """Both voxels flyable and the straight path between their centres through free voxels only."""
        a = np.asarray(a_vox, dtype=np.int64)
        b = np.asarray(b_vox, dtype=np.int64)
        if not (self.is_flyable(b) and bool(self.world.is_free(a))):
            return False
        path = segment_voxels(a + 0.5, b + 0.5)
        return bool(self.world.is_free(path).all())

    def is_flyable(self, vox: np.ndarray) -> bool:
        """Whether voxel `vox` (n, e, u) is in the grid, free, and its centre inside the mission volume."""
        vox = np.asarray(vox, dtype=np.int64)
        if not bool(self.world.in_grid(vox)):
            return False
        return bool(self.flyable[vox[0], vox[1], vox[2]])

    def action_targets(
        self,
        leader_vox: np.ndarray,
        follower_vox: np.ndarray,
        bearing_idx: int,
        spacing_vox: int,
        action: int,
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """(leader path (K,3), follower path (M,3), new bearing) of `action`, voxel indices, starts included.

        Translations move both by the action's delta (the follower to the leader's new voxel plus the
        formation offset); orbits keep the leader and fly the follower along the 45-degree arc.
        """
        leader = np.asarray(leader_vox, dtype=np.int64).reshape(3)
        follower = np.asarray(follower_vox, dtype=np.int64).reshape(3)
        a = int(action)
        if a in (ORBIT_CW, ORBIT_CCW):
            direction = int(ACTION_BEARING_STEP[a])
            arc = orbit_arc_vox(leader, int(bearing_idx), direction, spacing_vox)
            return leader[None, :], np.vstack([follower[None, :], arc]), (int(bearing_idx) + direction) % 8
        if a == RETURN:
            return leader[None, :], follower[None, :], int(bearing_idx)
        lt = leader + ACTION_DELTA_VOX[a]
        dn, de = formation_offset_vox(int(bearing_idx), spacing_vox)
        ft = lt + np.array([int(dn), int(de), 0], dtype=np.int64)
        return np.vstack([leader, lt]), np.vstack([follower, ft]), int(bearing_idx)

    def action_mask(
        self, leader_vox: np.ndarray, follower_vox: np.ndarray, bearing_idx: int, spacing_vox: int
    ) -> np.ndarray:
        """(9,) bool: which actions the shield allows from this pair configuration (return always)."""
        mask = np.zeros(NUM_ACTIONS, dtype=bool)
        for a in range(NUM_ACTIONS):
            if a == RETURN:
                mask[a] = True
                continue
            lp, fp, _ = self.action_targets(leader_vox, follower_vox, bearing_idx, spacing_vox, a)
            ok = all(self.voxel_path_ok(lp[i], lp[i + 1]) for i in range(len(lp) - 1))
            ok = ok and all(self.voxel_path_ok(fp[i], fp[i + 1]) for i in range(len(fp) - 1))
            if len(fp) > 1:
                ok = ok and self.is_flyable(fp[-1])
            mask[a] = ok
        return mask


@dataclass
class TargetAudit:
    """Position targets found in a tlog, and those that broke the mission volume."""

    targets: int = 0
    outside: int = 0
    in_occupied: int = 0
    by_sysid: dict[int, int] = field(default_factory=dict)
    first_violation: str | None = None

    @property
    def ok(self) -> bool:
        return self.outside == 0 and self.in_occupied == 0

    def to_dict(self) -> dict:
        return {
            "targets": self.targets,
            "outside_volume": self.outside,
            "in_occupied": self.in_occupied,
            "by_sysid": {str(k): v for k, v in sorted(self.by_sysid.items())},
            "first_violation": self.first_violation,
        }


def audit_tlog(path: str | Path, shield: Shield) -> TargetAudit:
    """Replay `path` with pymavlink and check every SET_POSITION_TARGET_GLOBAL_INT against `shield`.

    Only frames in MAV_FRAME_GLOBAL_INT / GLOBAL (altitude AMSL) are expected from lfscan; a target in
    any other frame counts as outside (lfscan never sends one).
    """
    from pymavlink import mavutil

    p = Path(path)
    if not p.exists():
        raise FlightError(f"no flight log at {p}")
    audit = TargetAudit()
    conn = mavutil.mavlink_connection(str(p), dialect="ardupilotmega")
    try:
        while True:
            m = conn.recv_match(type=["SET_POSITION_TARGET_GLOBAL_INT", "SET_POSITION_TARGET_LOCAL_NED"])
            if m is None:
                break
            audit.targets += 1
            ts = int(m.target_system)
            audit.by_sysid[ts] = audit.by_sysid.get(ts, 0) + 1
            if m.get_type() != "SET_POSITION_TARGET_GLOBAL_INT" or m.coordinate_frame not in (0, 5):
                audit.outside += 1
                audit.first_violation = (
                    audit.first_violation or f"target in frame {m.coordinate_frame} ({m.get_type()})"
                )
                continue
            n, e, d = shield.world.lla_to_ned(m.lat_int * 1e-7, m.lon_int * 1e-7, float(m.alt))
            why = shield.violation((float(n), float(e), float(d)), None)
            if why is not None:
                if "occupied voxel" in why:
                    audit.in_occupied += 1
                else:
                    audit.outside += 1
                audit.first_violation = audit.first_violation or f"system {ts}: {why}"
    finally:
        conn.close()
    return audit
