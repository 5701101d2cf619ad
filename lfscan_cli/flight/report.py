"""What a flight leaves in its run folder besides the logs: coverage.npz and summary.json.

- `tracks_arrays` / `write_coverage`: the measured and occupied grids, both trajectories (NED and
  WGS84, only positions with a GPS fix: the link drops lat = lon = 0), the step record.
- `write_summary`: summary.json, atomically. A flight writes `"status": "flying"` with its process id
  when it starts and after every step, and `"status": "done"` at the end; `run_status()` tells a
  live flight from a killed one (`"killed"`: status flying, process gone).
- `record_lag`: the flight package does not compute the lag (that is the analysis layer's, once, as
  `lfscan latency RUN` does); the caller stores it here.
"""

from __future__ import annotations

import io
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.atomic import atomic_write_bytes, atomic_write_json
from lfscan_cli.env.actions import ACTION_NAMES
from lfscan_cli.world import World

PAPER_COMMAND_PROPAGATION_MS = 70.0
"""The paper's measured command propagation delay (leader sample -> follower command), for comparison."""


def lag_fields(res: Any, window_unix_s: tuple[float, float]) -> dict[str, Any]:
    """The summary's view of a LatencyResult: `latency_s` is a number only for a confident lag.

    A flat MAE curve (no following visible) or a minimum on the edge of the sweep gives no lag, so
    `latency_s` and `ci95_s` are None; the raw minimum stays in `estimate_s` with the verdict.
    """
    following = bool(res.following)
    return {
        "latency_s": float(res.latency_s) if following else None,
        "ci95_s": [float(x) for x in res.ci95_s] if following else None,
        "estimate_s": float(res.latency_s),
        "verdict": res.verdict,
        "following": following,
        "flat": bool(res.flat),
        "edge": bool(res.edge),
        "window_unix_s": list(window_unix_s),
        "compared_s": float(res.compared_s),
    }


def tracks_arrays(world: World, tracks: dict[str, tuple[list[Any], np.ndarray]]) -> dict[str, np.ndarray]:
    """Per role: reception times, WGS84, NED (from the world origin), NED velocity, home NED."""
    out: dict[str, np.ndarray] = {}
    for role, (samples, home_ned) in tracks.items():
        if samples:
            a = np.array(
                [(p.t_unix_s, p.lat_deg, p.lon_deg, p.alt_m, p.vn_m_s, p.ve_m_s, p.vd_m_s) for p in samples]
            )
            n, e, d = world.lla_to_ned(a[:, 1], a[:, 2], a[:, 3])
            ned = np.stack([n, e, d], axis=1)
        else:
            a = np.zeros((0, 7))
            ned = np.zeros((0, 3))
        out[f"{role}_t_unix_s"] = a[:, 0]
        out[f"{role}_lla"] = a[:, 1:4]
        out[f"{role}_ned_m"] = ned
        out[f"{role}_vel_ned_m_s"] = a[:, 4:7]
        out[f"{role}_home_ned_m"] = np.asarray(home_ned, dtype=np.float64)
    return out


def write_coverage(
    run_dir: Path,
    world: World,
    measured: np.ndarray,
    home_vox: np.ndarray,
    steps: list[dict[str, Any]],
    tracks: dict[str, tuple[list[Any], np.ndarray]],
    measured_before: np.ndarray | None = None,
    campaign_sortie: int = 1,
) -> None:
    """coverage.npz (atomically): grids, voxel size, origin, coverage, the step record and the tracks.

    A campaign's sortie (`fly --continue`) also stores `measured_before` (the voxels its earlier
    sorties measured, carried in) and `campaign_sortie` (its number in the campaign), so the coverage
    figure can tell the campaign's map from this sortie's part of it.
    """
    free = max(1, world.free_count)
    extra: dict[str, Any] = {}
    if measured_before is not None:
        extra["measured_before"] = np.asarray(measured_before, dtype=bool)
        extra["campaign_sortie"] = np.int64(campaign_sortie)
    arrays: dict[str, Any] = dict(
        measured=measured,
        occupied=world.occupied,
        voxel_m=np.float64(world.voxel_m),
        origin_lla=np.asarray(world.origin_lla, dtype=np.float64),
        coverage=np.float64(np.count_nonzero(measured & ~world.occupied) / free),
        home_vox=home_vox,
        step_leader_vox=np.array([s.get("leader_vox", [-1, -1, -1]) for s in steps], dtype=np.int64).reshape(
            -1, 3
        ),
        step_follower_vox=np.array(
            [s.get("follower_vox", [-1, -1, -1]) for s in steps], dtype=np.int64
        ).reshape(-1, 3),
        step_action=np.array([ACTION_NAMES.index(s["action"]) for s in steps], dtype=np.int64),
        step_t_unix_s=np.array([s["t_unix_s"] for s in steps], dtype=np.float64),
        **tracks_arrays(world, tracks),
        **extra,
    )
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(Path(run_dir) / "coverage.npz", buf.getvalue())


def write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    """summary.json (atomically), `run_dir` first; a `"flying"` one carries this process's id."""
    doc: dict[str, Any] = {"run_dir": str(run_dir), **summary}
    if doc.get("status") == "flying":
        doc.setdefault("pid", os.getpid())
        doc.setdefault("host", socket.gethostname())
        doc["updated_unix_s"] = time.time()
    atomic_write_json(Path(run_dir) / "summary.json", doc)


def read_summary(run_dir: Path) -> dict[str, Any] | None:
    """summary.json of a run folder, or None when it is missing or not a JSON object."""
    try:
        doc = json.loads((Path(run_dir) / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def run_status(run_dir: Path) -> str:
    """'done', 'flying' (its process is alive), 'killed' (it says flying, its process is gone) or 'unknown'."""
    from lfscan_cli.flight.run_folder import pid_alive

    doc = read_summary(run_dir)
    if doc is None:
        return "unknown"
    status = doc.get("status")
    if status != "flying":
        return str(status) if isinstance(status, str) else "unknown"
    pid, host = doc.get("pid"), doc.get("host")
    if isinstance(pid, int) and host == socket.gethostname() and not pid_alive(pid):
        return "killed"
    return "flying"


def record_lag(run_dir: Path, lag: dict[str, Any]) -> dict[str, Any]:
    """Store a lag (the analysis layer's summary view of it) in summary.json; returns the new summary."""
    doc = read_summary(run_dir) or {"run_dir": str(run_dir)}
    doc.update(
        {
            "follower_lag_s": lag.get("latency_s"),
            "follower_lag_verdict": lag.get("verdict") or lag.get("why"),
            "follower_lag_ci95_s": lag.get("ci95_s"),
            "lag": lag,
        }
    )
    atomic_write_json(Path(run_dir) / "summary.json", doc)
    return doc


def load_campaign_map(run_dir: Path, world: World) -> tuple[np.ndarray, dict[str, Any]]:
    """(measured voxels, predecessor record) of an earlier run, for `fly --continue RUN`.

    The run must have flown this world (same grid and occupancy): FlightError otherwise. The record
    (run folder, its coverage, and its own predecessor's record) goes into the new summary.json.
    """
    import json

    from lfscan_cli.errors import FlightError

    run_dir = Path(run_dir)
    path = run_dir / "coverage.npz"
    try:
        with np.load(path) as z:
            measured = np.asarray(z["measured"], dtype=bool)
            occupied = np.asarray(z["occupied"], dtype=bool)
    except FileNotFoundError:
        raise FlightError(f"--continue {run_dir}: no coverage.npz there (not a flight run folder?)") from None
    except (OSError, KeyError, ValueError) as e:
        raise FlightError(f"--continue {run_dir}: cannot read coverage.npz ({e})") from None
    if occupied.shape != world.shape or not np.array_equal(occupied, world.occupied):
        raise FlightError(
            f"--continue {run_dir}: that run flew another world ({occupied.shape[0]} x {occupied.shape[1]} x "
            f"{occupied.shape[2]}); give the same --world / --seed"
        )
    before: dict[str, Any] = {}
    try:
        before = json.loads((run_dir / "summary.json").read_text()).get("continues") or {}
    except (OSError, ValueError):
        pass
    free = max(1, world.free_count)
    record = {
        "run_dir": str(run_dir),
        "coverage": float(np.count_nonzero(measured & ~world.occupied) / free),
        "continues": before or None,
    }
    return measured & ~world.occupied, record


def campaign_sortie(record: dict[str, Any] | None) -> int:
    """Which sortie of its campaign a run is, from its `continues` record (1: not a continuation)."""
    n = 1
    while isinstance(record, dict):
        n += 1
        record = record.get("continues")
    return n


def load_campaign_beams(run_dir: Path, gas: Any) -> Any:
    """The beams of an earlier run (its beams.csv: its own and, chained, its campaign's), or None.

    `gas` is this flight's GasConfig (None without --gas): a run that recorded simulated beams of
    another plume is refused (the campaign's beams would mix two truths). Only what makes the beams
    counts (`PLUME_FIELDS`: sources, wind, turbulence, air, background, sensor), not the seed or the
    env's settings (observation, rewards, `[gas.episode]`): `plume_mismatch` reads what the run recorded, in this
    version's form or an older one. FlightError (one line) for another plume or a beams.csv that
    cannot be read.
    """
    from lfscan_cli.errors import FlightError, GasError
    from lfscan_cli.gas.beamsfile import read_beams

    run_dir = Path(run_dir)
    path = run_dir / "beams.csv"
    if not path.exists():
        return None
    summary = read_summary(run_dir) or {}
    why = None
    if gas is not None:
        # A sortie flown without --gas only carried its predecessor's beams on: that one's plume counts.
        doc, seen = summary, {run_dir.resolve()}
        while not _has_plume_record(doc) and isinstance(doc.get("continues"), dict):
            before = Path(str(doc["continues"].get("run_dir", "")))
            if not before.is_dir() or before.resolve() in seen:
                break
            seen.add(before.resolve())
            doc = read_summary(before) or {}
        why = plume_mismatch(doc, gas)
    if why is not None:
        prev = summary.get("gas")
        name = prev.get("plume") if isinstance(prev, dict) else prev
        raise FlightError(
            f"--continue {run_dir}: its beams were simulated with another plume ({name}: {why}); "
            "give the same --gas file to carry the campaign's beams on"
        )
    try:
        return read_beams(path)
    except GasError as e:
        raise FlightError(f"--continue {run_dir}: {e}") from None


PLUME_FIELDS = (
    "sources",
    "wind",
    "turbulence",
    "sensor",
    "background_ppm",
    "temperature_k",
    "pressure_pa",
    "molar_mass_g_mol",
    "source_sigma_m",
)
"""The GasConfig fields that define a flight's simulated beams: the plume and the sensor. Not the
`seed` (which draw of the turbulence and the noise: another sortie of the same plume may take
another) nor the env's observation and reward settings (`r_gas_*`, `observe*`, `episode`)."""

# GasConfig's top-level fields in the versions whose runs stored the digest of the whole config
# (`legacy_gas_digests`): from fly --continue with beams (6945207) on, then with the env's gas
# observation (afdf819), then with observe_frame and the search rewards (6c65bb1). The nested tables
# (sources, wind, turbulence, sensor) have not changed since the first.
_LEGACY_SCHEMAS = (
    PLUME_FIELDS + ("seed", "r_gas_per_ppm_m"),
    PLUME_FIELDS + ("seed", "r_gas_per_ppm_m", "r_gas_log", "observe", "episode"),
    PLUME_FIELDS
    + (
        "seed",
        "r_gas_per_ppm_m",
        "r_gas_log",
        "observe",
        "episode",
        "observe_frame",
        "r_gas_found",
        "r_gas_high",
    ),
)


def _digest(doc: Any) -> str:
    import hashlib

    text = json.dumps(doc, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def plume_record(config: Any) -> dict[str, Any]:
    """The `PLUME_FIELDS` of a GasConfig as plain values (stored in the run's summary.json)."""
    from lfscan_cli.config import to_dict

    doc = to_dict(config)
    return {k: doc[k] for k in PLUME_FIELDS}


def gas_config_digest(config: Any) -> str:
    """A short digest of the plume and sensor of a GasConfig (which plume a run's beams came from)."""
    return _digest(plume_record(config))


def legacy_gas_digests(config: Any) -> set[str]:
    """The digests a run recorded before `PLUME_FIELDS` (of the whole GasConfig, as it then was) for
    this plume and seed: each older field set with this config's env settings or their defaults."""
    import dataclasses

    from lfscan_cli.config import to_dict

    mine = to_dict(config)
    keep = (*PLUME_FIELDS, "seed")  # the seed was in every older digest: this config's
    default = to_dict(dataclasses.replace(type(config)(), **{k: getattr(config, k) for k in keep}))
    return {_digest({k: doc[k] for k in keys}) for keys in _LEGACY_SCHEMAS for doc in (mine, default)}


def _differences(stored: Any, obj: Any, where: str, only: tuple[str, ...] | None = None) -> list[str]:
    """What differs between a stored plain record and a config value, as 'name there, here' texts (a
    dataclass field the record lacks, added since, counts as its default); `only`: these fields."""
    import dataclasses

    from lfscan_cli.config import to_dict

    if dataclasses.is_dataclass(obj) and isinstance(stored, dict):
        out = []
        for f in dataclasses.fields(obj):
            if only is not None and f.name not in only:
                continue
            name = f"{where}.{f.name}" if where else f.name
            if f.name in stored:
                out += _differences(stored[f.name], getattr(obj, f.name), name)
            elif f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                d = f.default if f.default is not dataclasses.MISSING else f.default_factory()
                if to_dict_value(getattr(obj, f.name)) != to_dict_value(d):
                    out.append(f"{name} (not recorded there) {to_dict_value(getattr(obj, f.name))!r} here")
        return out
    if isinstance(obj, tuple | list) and isinstance(stored, list):
        if len(obj) != len(stored):
            return [f"{where} ({len(stored)} there, {len(obj)} here)"]
        return [
            d
            for i, (a, b) in enumerate(zip(stored, obj, strict=True))
            for d in _differences(a, b, f"{where}[{i}]")
        ]
    mine = to_dict(obj) if dataclasses.is_dataclass(obj) else to_dict_value(obj)
    return [] if mine == stored else [f"{where} {stored!r} there, {mine!r} here"]


def to_dict_value(x: Any) -> Any:
    """A config value as `to_dict` stores it (dataclasses as dicts, tuples as lists)."""
    import dataclasses

    from lfscan_cli.config import to_dict

    if dataclasses.is_dataclass(x):
        return to_dict(x)
    if isinstance(x, tuple | list):
        return [to_dict_value(v) for v in x]
    return x


def _has_plume_record(summary: dict[str, Any]) -> bool:
    g = summary.get("gas")
    return (
        isinstance(g, dict) and ("plume_config" in g or "plume_digest" in g)
    ) or "gas_plume_digest" in summary


def plume_mismatch(summary: dict[str, Any], config: Any) -> str | None:
    """Why an earlier run's beams came from another plume than GasConfig `config`, or None when they
    did not (or the run recorded no plume: it flew without --gas, or was killed before its summary).

    This version's runs store `plume_config` (`plume_record`): compared field by field. Older ones
    stored only `plume_digest` of the whole config: accepted when it is one of `legacy_gas_digests`.
    """
    prev = summary.get("gas")
    if not isinstance(prev, dict):
        prev = {}
    stored = prev.get("plume_config")
    if isinstance(stored, dict):
        diff = _differences(stored, config, "", PLUME_FIELDS)
        return None if not diff else "; ".join(diff[:3]) + (" ..." if len(diff) > 3 else "")
    theirs = prev.get("plume_digest") or summary.get("gas_plume_digest")
    if not isinstance(theirs, str):
        return None
    if theirs == gas_config_digest(config) or theirs in legacy_gas_digests(config):
        return None
    return f"plume digest {theirs} there, {gas_config_digest(config)} here"


def carry_beams(beams: Any, run_dir: Path) -> int:
    """Write a campaign's earlier beams as the start of `run_dir`/beams.csv; returns how many (0: none)."""
    if beams is None or len(beams) == 0:
        return 0
    from lfscan_cli.gas.beamsfile import write_beams

    write_beams(Path(run_dir) / "beams.csv", beams)
    return len(beams)
