"""`wind.csv`: a met station's record of the wind over a campaign, and the wander the inversion takes from it.

Columns, exactly and in this order (a header line first):

    t_unix_s, from_deg, speed_mps

`from_deg` the direction the wind blows FROM (degrees from north, clockwise), `speed_mps` at the
station's height (the reference height of `gas flux`). A station samples at about 1 Hz; its single
readings carry gusts the plume does not follow, so `wander_deg` averages them over `smooth_s`
seconds before it gives the inversion, per beam, the direction's departure from the campaign's mean.

`WindWriter` appends and flushes row by row (a flight writes its simulated station's record as it
flies: `lfscan fly --gas`); `read_wind` refuses anything that is not a wind record with one line
naming what is wrong.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfscan_cli.errors import GasError

WIND_COLUMNS = ("t_unix_s", "from_deg", "speed_mps")


@dataclass
class WindRecord:
    """A station's readings: time (UNIX s, increasing), FROM direction (deg), speed (m/s)."""

    t_unix_s: np.ndarray
    from_deg: np.ndarray
    speed_mps: np.ndarray

    def __len__(self) -> int:
        return int(self.t_unix_s.shape[0])

    def _within(self, t0_s: float | None, t1_s: float | None) -> np.ndarray:
        m = np.ones(len(self), dtype=bool)
        if t0_s is not None:
            m &= self.t_unix_s >= t0_s
        if t1_s is not None:
            m &= self.t_unix_s <= t1_s
        if not m.any():
            raise GasError("the wind record has no reading within the beams' time span")
        return m

    def mean_from_deg(self, t0_s: float | None = None, t1_s: float | None = None) -> float:
        """The circular mean FROM direction over [t0_s, t1_s] (the whole record by default), degrees."""
        a = np.radians(self.from_deg[self._within(t0_s, t1_s)])
        return float(math.degrees(math.atan2(np.sin(a).mean(), np.cos(a).mean())) % 360.0)

    def mean_speed_mps(self, t0_s: float | None = None, t1_s: float | None = None) -> float:
        """The mean speed over [t0_s, t1_s], m/s."""
        return float(self.speed_mps[self._within(t0_s, t1_s)].mean())

    def wander_deg(self, t_s: np.ndarray, mean_from_deg: float, smooth_s: float = 10.0) -> np.ndarray:
        """(M,) the FROM direction at times t_s minus `mean_from_deg` (wrapped to [-180, 180)), the
        readings first averaged over a centred window of `smooth_s` seconds (in time, not samples)."""
        d = (self.from_deg - mean_from_deg + 180.0) % 360.0 - 180.0
        t = self.t_unix_s
        if smooth_s > 0 and len(t) > 1:
            c = np.concatenate([[0.0], np.cumsum(d)])
            lo = np.searchsorted(t, t - 0.5 * smooth_s, side="left")
            hi = np.searchsorted(t, t + 0.5 * smooth_s, side="right")
            d = (c[hi] - c[lo]) / (hi - lo)
        return np.interp(np.asarray(t_s, dtype=np.float64), t, d)

    def check_spans(self, t_s: np.ndarray, slack_s: float = 5.0) -> None:
        """Refuse beams the record does not cover (more than `slack_s` before its first or after its
        last reading)."""
        t_s = np.asarray(t_s, dtype=np.float64)
        lo, hi = float(self.t_unix_s[0]), float(self.t_unix_s[-1])
        out = int(np.sum((t_s < lo - slack_s) | (t_s > hi + slack_s)))
        if out:
            raise GasError(
                f"the wind record ({lo:.0f}-{hi:.0f} s UNIX) does not cover {out} of {len(t_s)} beams "
                f"({float(t_s.min()):.0f}-{float(t_s.max()):.0f} s): give the station's record of the campaign "
                "(--wind-file) or the mean wind alone (--no-wind-file)"
            )


class WindWriter:
    """Appends readings to a wind.csv (header written when the file is new), flushing every call."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        try:
            self._f = self.path.open("a", encoding="utf-8", newline="")
        except OSError as e:
            raise GasError(f"cannot write wind file {self.path}: {e.strerror or e}") from None
        if new:
            self._f.write(",".join(WIND_COLUMNS) + "\n")
            self._f.flush()
        self.rows = 0

    def write(self, t_unix_s: float, from_deg: float, speed_mps: float) -> None:
        self._f.write(f"{t_unix_s:.3f},{from_deg % 360.0:.2f},{speed_mps:.3f}\n")
        self._f.flush()
        self.rows += 1

    def close(self) -> None:
        self._f.close()


def write_wind(path: str | Path, record: WindRecord) -> Path:
    """Write a whole wind.csv atomically."""
    from lfscan_cli.atomic import atomic_write_bytes

    lines = [",".join(WIND_COLUMNS)]
    for t, d, v in zip(record.t_unix_s, record.from_deg, record.speed_mps, strict=True):
        lines.append(f"{t:.3f},{d % 360.0:.2f},{v:.3f}")
    try:
        return atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    except OSError as e:
        raise GasError(f"cannot write wind file {path}: {e.strerror or e}") from None


def resolve_wind_path(path: str | Path) -> Path:
    """A run folder -> its wind.csv; a file -> itself."""
    p = Path(path)
    if p.is_dir():
        q = p / "wind.csv"
        if not q.exists():
            raise GasError(f"run folder {p} has no wind.csv (give the station's record as a file)")
        return q
    if not p.exists():
        raise GasError(f"no such wind file or run folder: {p}")
    return p


def read_wind(path: str | Path) -> WindRecord:
    """Read a wind.csv (or a run folder's). A torn last line (a flight cut off mid-write) is dropped;
    readings are sorted by time."""
    p = resolve_wind_path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise GasError(f"{p} is not a wind file (not UTF-8 text)") from None
    except OSError as e:
        raise GasError(f"cannot read wind file {p}: {e.strerror or e}") from None
    lines = text.splitlines()
    if not lines:
        raise GasError(f"{p} is empty (a wind file starts with the header {','.join(WIND_COLUMNS)})")
    header = [h.strip() for h in next(csv.reader([lines[0]]))]
    if tuple(header) != WIND_COLUMNS:
        raise GasError(f"{p} is not a wind file: the header must be {','.join(WIND_COLUMNS)}")
    rows = []
    torn_ok = not text.endswith("\n")
    body = lines[1:]
    for i, line in enumerate(body, start=2):
        if not line.strip():
            continue
        try:
            vals = [float(x) for x in line.split(",")]
            if len(vals) != len(WIND_COLUMNS):
                raise ValueError
        except ValueError:
            if torn_ok and i == len(body) + 1:
                break
            raise GasError(f"{p} line {i}: expected {len(WIND_COLUMNS)} numbers, got {line[:80]!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise GasError(f"{p} line {i}: values must be finite numbers")
        if vals[2] < 0:
            raise GasError(f"{p} line {i}: speed_mps must be >= 0, got {vals[2]}")
        rows.append(vals)
    if len(rows) < 2:
        raise GasError(f"{p} holds {len(rows)} reading(s); a wind record needs at least 2")
    a = np.asarray(rows, dtype=np.float64)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return WindRecord(a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy())


def simulated_station(
    plume,
    t_s: np.ndarray,
    rng: np.random.Generator,
    *,
    direction_noise_deg: float = 3.0,
    speed_noise_rel: float = 0.1,
) -> WindRecord:
    """A met station's readings of a simulated plume's wind at times t_s: the plume's FROM direction
    (its mean and the meander) plus white noise of `direction_noise_deg` (the gusts a single reading
    sees and the plume does not), the mean speed times 1 + N(0, `speed_noise_rel`)."""
    t = np.asarray(t_s, dtype=np.float64)
    d = plume.direction_from_deg(t) + rng.normal(0.0, direction_noise_deg, t.shape)
    sp = plume.config.wind.speed_mps * np.maximum(1.0 + rng.normal(0.0, speed_noise_rel, t.shape), 0.0)
    return WindRecord(t, d % 360.0, sp)
