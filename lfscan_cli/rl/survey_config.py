"""`[survey]`: where the plume-survey policy expects the release and how it lays out its transects.

A user gives the suspected release area (a facility's footprint, a well pad) as a box, either in the
world's local frame (metres north and east of the world's origin, the south-west corner of the grid)
or in latitude and longitude (converted with the world's origin, pymap3d). Without a box the area is
the envelope of benchmarks/gas_targets.py's cases: 0.25-0.4 world widths upwind of the world's centre
and 0.15 widths either side of the wind axis through it (it moves with the wind: a benchmark places
the release relative to the wind, a real site does not - give the box there).

    [survey]
    release_north_m = [40.0, 60.0]     # or release_lat_deg = [47.3981, 47.3983]
    release_east_m = [20.0, 44.0]      #    release_lon_deg = [8.5459, 8.5462]
    planes_m = [-4.0, 4.0, 12.0, 20.0, 28.0, 40.0, 52.0, 64.0, 76.0]
    near_plane_m = 24.0
    margin_m = 21.0
    stack_layers = 3
    repeat_passes = 0
    revisit_passes = 2
    repeat_pad_m = 12.0

The transects are crosswind lines in planes `planes_m` metres downwind of the area's centre (a
negative or small distance is a plane inside the area, downwind of the releases in its upwind part),
each reaching `margin_m` beyond the area's crosswind edges.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from lfscan_cli.config import check, from_dict, invalid, load_toml, setting
from lfscan_cli.errors import ConfigError

PLANES_M = (-4.0, 4.0, 12.0, 20.0, 28.0, 40.0, 52.0, 64.0, 76.0)
"""Default planes, metres downwind of the release area's centre: 8 m apart from inside the area to
28 m beyond its centre (a ground release in stable air, or a weak one in a fast wind, shows only in
its first tens of metres), then 12 m apart. The envelope's centre lies 0.325 widths upwind of the
world's centre (41.6 m in the default 128 m world): 45.6 m upwind to 34.4 m downwind of it."""


@dataclass(frozen=True)
class SurveyConfig:
    """The plume-survey policy's release area and transect layout (module docstring)."""

    TABLE: ClassVar[str] = "survey"

    release_north_m: tuple[float, float] | None = setting(None, ge=-1e6, le=1e6)
    """Suspected release area's south and north edges, metres north of the world's origin (with release_east_m)."""
    release_east_m: tuple[float, float] | None = setting(None, ge=-1e6, le=1e6)
    """Suspected release area's west and east edges, metres east of the world's origin (with release_north_m)."""
    release_lat_deg: tuple[float, float] | None = setting(None, ge=-90.0, le=90.0)
    """Or the area's south and north edges as latitudes, degrees WGS84 (with release_lon_deg)."""
    release_lon_deg: tuple[float, float] | None = setting(None, ge=-180.0, le=180.0)
    """Or the area's west and east edges as longitudes, degrees WGS84 (with release_lat_deg)."""
    envelope_upwind_frac: tuple[float, float] = setting((0.25, 0.4), ge=-0.5, le=0.5)
    """Without a given area: its nearest and farthest distance upwind of the world's centre, world widths."""
    envelope_side_frac: float = setting(0.15, ge=0.0, le=0.5)
    """Without a given area: its half-width across the wind, world widths."""
    planes_m: tuple[float, ...] = setting(PLANES_M, ge=-1000.0, le=1000.0)
    """Transect planes, metres downwind of the release area's centre (flown nearest first)."""
    near_plane_m: float = setting(24.0, ge=-1000.0, le=1000.0)
    """Planes nearer than this (m downwind of the area's centre) fly only the area's ground levels, no stack."""
    margin_m: float = setting(21.0, ge=0.0, le=1000.0)
    """How far a transect reaches beyond the area's crosswind edges, metres."""
    stack_layers: int = setting(3, ge=1, le=16)
    """Layers flown per ground level of the area: that level and the ones above it, voxels."""
    repeat_passes: int = setting(0, ge=0, le=20)
    """With the laser read live: passes flown again over the part of a leg where the plume read,
    right after the leg (back and forth; each a new sample of the unsteady plume). 0: none."""
    revisit_passes: int = setting(2, ge=0, le=20)
    """With the laser read live: at the start of every later sortie, passes over each plume segment
    the campaign has read so far (back and forth), before the rest of the plan. 0: none."""
    repeat_pad_m: float = setting(12.0, ge=0.0, le=1000.0)
    """A repeat pass reaches this far beyond where the plume read, metres along the leg."""

    def __post_init__(self) -> None:
        check(self)
        for a, b in (("release_north_m", "release_east_m"), ("release_lat_deg", "release_lon_deg")):
            for k in (a, b):
                v = getattr(self, k)
                if v is not None and (len(v) != 2 or v[0] > v[1]):
                    raise invalid(self, k, f"must be [low, high] with low <= high, got {list(v)}")
            if (getattr(self, a) is None) != (getattr(self, b) is None):
                raise invalid(
                    self,
                    a if getattr(self, a) is None else b,
                    f"must be given with {b if getattr(self, a) is None else a}",
                )
        if self.release_north_m is not None and self.release_lat_deg is not None:
            raise invalid(
                self, "release_lat_deg", "and release_north_m both place the area: give one of them"
            )
        lo, hi = self.envelope_upwind_frac
        if len(self.envelope_upwind_frac) != 2 or lo > hi:
            raise invalid(
                self, "envelope_upwind_frac", f"must be [near, far] with near <= far, got {[lo, hi]}"
            )
        if not self.planes_m:
            raise invalid(self, "planes_m", "must list at least one plane")

    @property
    def has_area(self) -> bool:
        """A release area is given (else the envelope is used)."""
        return self.release_north_m is not None or self.release_lat_deg is not None

    def in_world(self, world) -> SurveyConfig:
        """This config with a lat/lon area converted to the world's local metres (pymap3d, the world's
        origin); ConfigError (one line) when the area is not inside the world's ground footprint."""
        if not self.has_area:
            return self
        x, y, _ = world.shape
        vm = float(world.voxel_m)
        if self.release_lat_deg is not None:
            import pymap3d

            lat0, lon0, alt0 = world.origin_lla
            la, lo = self.release_lat_deg, self.release_lon_deg
            lat = np.array([la[0], la[0], la[1], la[1]])
            lon = np.array([lo[0], lo[1], lo[0], lo[1]])  # type: ignore[index]
            n, e, _ = pymap3d.geodetic2ned(lat, lon, alt0, lat0, lon0, alt0)
            north, east = (float(n.min()), float(n.max())), (float(e.min()), float(e.max()))
            names, where = ("release_lat_deg", "release_lon_deg"), f" at lat {lat0:.6f}, lon {lon0:.6f}"
        else:
            north, east = self.release_north_m, self.release_east_m  # type: ignore[assignment]
            names, where = ("release_north_m", "release_east_m"), ""
        for key, (lo_, hi_), size, axis in (
            (names[0], north, x * vm, "north"),
            (names[1], east, y * vm, "east"),
        ):
            if not (0.0 <= lo_ and hi_ <= size):
                raise ConfigError(
                    f"survey.{key} {list(getattr(self, key))} puts the release area outside the world "
                    f"(0..{size:g} m {axis} of its origin{where})"
                )
        return dataclasses.replace(
            self, release_north_m=north, release_east_m=east, release_lat_deg=None, release_lon_deg=None
        )

    def area(self, world_shape: tuple[int, int, int], voxel_m: float, downwind: np.ndarray):
        """(centre (2,) metres north/east, crosswind extent (lo, hi) metres from the centre, a function of
        (X, Y, 2) column-centre metres -> bool: columns a release in the area can stand on) for the wind
        towards `downwind` (north, east unit); the lat/lon form must have been converted (`in_world`)."""
        x, y, _ = world_shape
        vm = float(voxel_m)
        d = np.asarray(downwind, dtype=np.float64)
        c = np.array([-d[1], d[0]])
        if self.release_lat_deg is not None:
            raise ConfigError(
                "survey.release_lat_deg needs the world's origin: convert it with in_world(world)"
            )
        if self.release_north_m is not None:
            (n0, n1), (e0, e1) = self.release_north_m, self.release_east_m  # type: ignore[misc]
            centre = np.array([0.5 * (n0 + n1), 0.5 * (e0 + e1)])
            corners = np.array([[n0, e0], [n0, e1], [n1, e0], [n1, e1]]) - centre
            side = corners @ c

            def inside(p: np.ndarray) -> np.ndarray:
                # A voxel's margin: a release anywhere in a column its box touches.
                return (
                    (p[..., 0] >= n0 - vm)
                    & (p[..., 0] <= n1 + vm)
                    & (p[..., 1] >= e0 - vm)
                    & (p[..., 1] <= e1 + vm)
                )

            return centre, (float(side.min()), float(side.max())), inside
        w = min(x, y) * vm
        mid = np.array([0.5 * x * vm, 0.5 * y * vm])
        f0, f1 = self.envelope_upwind_frac
        centre = mid - 0.5 * (f0 + f1) * w * d
        half = self.envelope_side_frac * w

        def inside_env(p: np.ndarray) -> np.ndarray:
            rel = p - mid
            up = -(rel @ d)
            return (up >= f0 * w - vm) & (up <= f1 * w + vm) & (np.abs(rel @ c) <= half + vm)

        return centre, (-half, half), inside_env


def load_survey_config(table: dict[str, Any] | None, where: str = "survey") -> SurveyConfig:
    """SurveyConfig from a `[survey]` table (unknown keys and bad values: one-line ConfigError)."""
    return from_dict(SurveyConfig, table, where=where)


def load_survey_file(path) -> SurveyConfig:
    """SurveyConfig from a TOML file's `[survey]` table (the file may hold other tables too)."""
    doc = load_toml(path)
    if "survey" not in doc:
        raise ConfigError(f"{path} has no [survey] table")
    return load_survey_config(doc["survey"])
