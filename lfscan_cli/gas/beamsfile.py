"""`beams.csv`: one row per beam, the interface between flights (simulated or real) and the analysis.

Columns, exactly and in this order (a header line first):

    t_unix_s, leader_lat_deg, leader_lon_deg, leader_alt_m, follower_lat_deg, follower_lon_deg,
    follower_alt_m, ppm_m

Positions WGS84, altitudes AMSL (metres), `ppm_m` the whole path integral including background.
`BeamsWriter` appends and flushes row by row (a flight that stops leaves every beam measured so far);
`read_beams` refuses anything that is not a beams file with one line naming what is wrong.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.errors import GasError

BEAMS_COLUMNS = (
    "t_unix_s",
    "leader_lat_deg",
    "leader_lon_deg",
    "leader_alt_m",
    "follower_lat_deg",
    "follower_lon_deg",
    "follower_alt_m",
    "ppm_m",
)


@dataclass
class Beams:
    """Beams as arrays: time (UNIX s), leader and follower (lat_deg, lon_deg, alt_m AMSL), ppm*m."""

    t_unix_s: np.ndarray
    leader_lla: np.ndarray
    """(M, 3) lat_deg, lon_deg, alt_m AMSL."""
    follower_lla: np.ndarray
    """(M, 3) lat_deg, lon_deg, alt_m AMSL."""
    ppm_m: np.ndarray

    def __len__(self) -> int:
        return int(self.t_unix_s.shape[0])

    def subset(self, mask: np.ndarray) -> Beams:
        return Beams(self.t_unix_s[mask], self.leader_lla[mask], self.follower_lla[mask], self.ppm_m[mask])

    def local_m(self, world) -> tuple[np.ndarray, np.ndarray]:
        """(leader, follower) as (M, 3) local metres (north, east, up) from the world origin."""
        ln, le, ld = world.lla_to_ned(self.leader_lla[:, 0], self.leader_lla[:, 1], self.leader_lla[:, 2])
        fn, fe, fd = world.lla_to_ned(
            self.follower_lla[:, 0], self.follower_lla[:, 1], self.follower_lla[:, 2]
        )
        return (
            np.stack([np.asarray(ln), np.asarray(le), -np.asarray(ld)], axis=1).reshape(-1, 3),
            np.stack([np.asarray(fn), np.asarray(fe), -np.asarray(fd)], axis=1).reshape(-1, 3),
        )


def _row(values) -> str:
    t, la, lo, al, fla, flo, fal, v = values
    return f"{t:.3f},{la:.8f},{lo:.8f},{al:.3f},{fla:.8f},{flo:.8f},{fal:.3f},{v:.4f}\n"


class BeamsWriter:
    """Appends beams to a beams.csv (header written when the file is new), flushing every call."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        try:
            self._f = self.path.open("a", encoding="utf-8", newline="")
        except OSError as e:
            raise GasError(f"cannot write beams file {self.path}: {e.strerror or e}") from None
        if new:
            self._f.write(",".join(BEAMS_COLUMNS) + "\n")
            self._f.flush()
        self.rows = 0

    def write(self, t_unix_s, leader_lla, follower_lla, ppm_m) -> None:
        """Append M beams: t (M,), leader/follower (M, 3) lat/lon/alt AMSL, ppm_m (M,)."""
        t = np.atleast_1d(np.asarray(t_unix_s, dtype=np.float64))
        la = np.asarray(leader_lla, dtype=np.float64).reshape(-1, 3)
        fo = np.asarray(follower_lla, dtype=np.float64).reshape(-1, 3)
        v = np.atleast_1d(np.asarray(ppm_m, dtype=np.float64))
        buf = io.StringIO()
        for i in range(len(t)):
            buf.write(_row((t[i], *la[i], *fo[i], v[i])))
        self._f.write(buf.getvalue())
        self._f.flush()
        self.rows += len(t)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> BeamsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_beams(path: str | Path, beams: Beams) -> Path:
    """Write a whole beams.csv atomically."""
    from lfscan_cli.atomic import atomic_write_bytes

    buf = io.StringIO()
    buf.write(",".join(BEAMS_COLUMNS) + "\n")
    for i in range(len(beams)):
        buf.write(_row((beams.t_unix_s[i], *beams.leader_lla[i], *beams.follower_lla[i], beams.ppm_m[i])))
    try:
        return atomic_write_bytes(path, buf.getvalue().encode())
    except OSError as e:
        raise GasError(f"cannot write beams file {path}: {e.strerror or e}") from None


def resolve_beams_path(path: str | Path) -> Path:
    """A run folder -> its beams.csv; a file -> itself."""
    p = Path(path)
    if p.is_dir():
        q = p / "beams.csv"
        if not q.exists():
            raise GasError(
                f"run folder {p} has no beams.csv (fly with --gas PLUME.toml, or lfscan gas ingest)"
            )
        return q
    if not p.exists():
        raise GasError(f"no such beams file or run folder: {p}")
    return p


def read_beams(path: str | Path) -> Beams:
    """Read a beams.csv (or a run folder's). A torn last line (a flight cut off mid-write) is dropped."""
    p = resolve_beams_path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise GasError(f"{p} is not a beams file (not UTF-8 text)") from None
    except OSError as e:
        raise GasError(f"cannot read beams file {p}: {e.strerror or e}") from None
    lines = text.splitlines()
    if not lines:
        raise GasError(f"{p} is empty (a beams file starts with the header {','.join(BEAMS_COLUMNS)})")
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    if tuple(header) != BEAMS_COLUMNS:
        raise GasError(f"{p} is not a beams file: the header must be {','.join(BEAMS_COLUMNS)}")
    rows = []
    torn_ok = not text.endswith("\n")
    body = lines[1:]
    for i, line in enumerate(body, start=2):
        if not line.strip():
            continue
        parts = line.split(",")
        try:
            vals = [float(x) for x in parts]
            if len(vals) != len(BEAMS_COLUMNS):
                raise ValueError
        except ValueError:
            if torn_ok and i == len(body) + 1:
                break
            raise GasError(
                f"{p} line {i}: expected {len(BEAMS_COLUMNS)} numbers, got {line[:80]!r}"
            ) from None
        if not all(math.isfinite(v) for v in vals):
            raise GasError(f"{p} line {i}: values must be finite numbers")
        if not (
            -90 <= vals[1] <= 90
            and -90 <= vals[4] <= 90
            and -180 <= vals[2] <= 180
            and -180 <= vals[5] <= 180
        ):
            raise GasError(f"{p} line {i}: latitude/longitude out of range")
        if vals[7] < 0:
            raise GasError(f"{p} line {i}: ppm_m must be >= 0, got {vals[7]}")
        rows.append(vals)
    if not rows:
        raise GasError(f"{p} holds no beams (only the header)")
    a = np.asarray(rows, dtype=np.float64)
    return Beams(a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:7].copy(), a[:, 7].copy())
