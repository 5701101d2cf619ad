"""The gas commands' work, as library calls returning plain summaries (the CLI only parses and renders).

    reconstruct_beams(input, world=..., truth=..., out=...)  -> dict (lfscan gas reconstruct)
    emission(input, world=..., wind=..., method=...)         -> dict (lfscan gas flux)
    ingest_run(sensor, run, ...)                              -> dict (lfscan gas ingest)

`input` is a run folder (its beams.csv) or a beams file; the world is a world file, or for a flight
run folder its coverage.npz (the world it flew). A met station's wind record (`windfile`) is a given
wind.csv, or a run folder's own (a flight with --gas writes one) unless told not to; with one, the
mean wind not given is the record's over the beams' span.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

import numpy as np

from lfscan_cli.errors import GasError
from lfscan_cli.gas.beamsfile import read_beams, resolve_beams_path, write_beams
from lfscan_cli.gas.config import GasConfig, WindConfig, load_gas_config
from lfscan_cli.gas.flux import FluxConfig, estimate_emission, invert_source, model_field, record_wander
from lfscan_cli.gas.plume import Plume, voxel_mean_excess_ppm
from lfscan_cli.gas.reconstruct import (
    ReconstructConfig,
    build_system,
    peak,
    reconstruct_system,
    save_field,
    truth_metrics,
)


def load_world_for(input_path: str | Path, world_path: str | Path | None):
    """The world to analyse `input_path` on: `world_path`, else a run folder's coverage.npz."""
    from lfscan_cli.world.grid import World, load_world

    if world_path is not None:
        return load_world(world_path)
    p = Path(input_path)
    cov = p / "coverage.npz" if p.is_dir() else p.parent / "coverage.npz"
    if cov.is_file():
        try:
            with np.load(cov, allow_pickle=False) as z:
                return World(
                    occupied=np.ascontiguousarray(z["occupied"]).astype(bool),
                    voxel_m=float(z["voxel_m"]),
                    origin_lla=tuple(np.asarray(z["origin_lla"], dtype=float).tolist()),
                )
        except (KeyError, ValueError, OSError) as e:
            raise GasError(f"cannot read the flight's world from {cov}: {e}; give --world") from None
    raise GasError(f"give --world: {p} is not a flight run folder with a coverage.npz")


def truth_field(plume_cfg: GasConfig, world, t_unix_s: np.ndarray | None) -> tuple[Plume, np.ndarray]:
    """(plume, true voxel-mean excess ppm): the plume averaged over the beams' time span.

    The meander is averaged over 24 times spread over the span (the directions this campaign's air
    really took); the puffs are left out, their factor has mean 1 by construction."""
    plume = Plume(plume_cfg, world)
    turb = plume_cfg.turbulence
    times = None
    mean_cfg = dataclasses.replace(plume_cfg, turbulence=dataclasses.replace(turb, puff_rel=0.0))
    if t_unix_s is not None and len(t_unix_s) and turb.meander_deg > 0:
        times = np.linspace(float(np.min(t_unix_s)), float(np.max(t_unix_s)), 24)
    return plume, voxel_mean_excess_ppm(Plume(mean_cfg, world), world, points=3, times_s=times)


def wind_record_for(input_path: str | Path, wind_file: str | Path | None, use_run_record: bool = True):
    """(record, its path) - the given wind file's, else a run folder's wind.csv (when
    `use_run_record`), else (None, None)."""
    from lfscan_cli.gas.windfile import read_wind, resolve_wind_path

    if wind_file is not None:
        return read_wind(wind_file), str(resolve_wind_path(wind_file))
    p = Path(input_path)
    if use_run_record and p.is_dir() and (p / "wind.csv").exists():
        return read_wind(p), str(p / "wind.csv")
    return None, None


def _mean_wind(wind: WindConfig, record, t_unix_s: np.ndarray, speed_given: bool, direction_given: bool):
    """The wind with its mean speed / direction taken from the record over the beams' span where not given."""
    if speed_given and direction_given:
        return wind
    if record is None:
        raise GasError(
            "give the mean wind (--wind-speed-mps and --wind-from-deg) or a wind record (--wind-file)"
        )
    t0, t1 = float(np.min(t_unix_s)), float(np.max(t_unix_s))
    speed = wind.speed_mps if speed_given else record.mean_speed_mps(t0, t1)
    if not speed > 0:
        raise GasError(f"the wind record's mean speed over the beams is {speed:g} m/s; a plume needs wind")
    return dataclasses.replace(
        wind, speed_mps=speed, from_deg=wind.from_deg if direction_given else record.mean_from_deg(t0, t1)
    )


def reconstruct_beams(
    input_path: str | Path,
    *,
    world_path: str | Path | None = None,
    truth_path: str | Path | None = None,
    out: str | Path | None = None,
    config: ReconstructConfig | None = None,
    model_wind: WindConfig | None = None,
    stability_known: bool = False,
    fconfig: FluxConfig | None = None,
    wind_file: str | Path | None = None,
    use_run_record: bool = True,
    speed_given: bool = True,
    direction_given: bool = True,
) -> dict:
    """Reconstruct the field of a run's or a file's beams; with a truth plume, the error metrics.

    `model_wind` (the mean wind): the model-based reconstruction - the plume fitted to the beams
    (`invert_source`, the class given when `stability_known`) is the prior, the beams correct it
    where they reach and it stands elsewhere; without it the purely tomographic field. With a wind
    record (`wind_record_for`) the fitted plume follows the record's wander."""
    config = config or ReconstructConfig()
    world = load_world_for(input_path, world_path)
    beams = read_beams(input_path)
    truth_cfg = load_gas_config(truth_path) if truth_path is not None else None
    system = build_system(beams, world, dilate_vox=config.support_vox)
    rec = reconstruct_system(system, world, config)
    model_info: dict = {}
    if model_wind is not None:
        record, record_path = wind_record_for(input_path, wind_file, use_run_record)
        model_wind = _mean_wind(model_wind, record, beams.t_unix_s, speed_given, direction_given)
        gas = dataclasses.replace(GasConfig(), wind=model_wind)  # the sensor's ppm at 288 K, 1 atm
        fconfig = fconfig or FluxConfig()
        inv = invert_source(
            system, world, gas, model_wind, stability=model_wind.stability if stability_known else None,
            cfg=fconfig, **record_wander(record, system, model_wind, fconfig),
        )  # fmt: skip
        prior = model_field(inv, world, gas, model_wind)
        rec = reconstruct_system(system, world, config, prior_ppm=prior, check_plume=False)
        model_info = {
            "model_emission_g_s": inv["emission_g_s"],
            "model_source_lla": inv["source_lla"],
            "model_stability": inv["stability"],
            "model_meander_deg": inv["meander_deg"],
            "wind_speed_mps": model_wind.speed_mps,
            "wind_from_deg": model_wind.from_deg,
            "wind_record": record_path,
        }
    pk, pk_lla = peak(rec, world)
    summary: dict = {
        "beams_file": str(resolve_beams_path(input_path)),
        "reconstruction": "model-based" if model_wind is not None else "tomographic",
        **model_info,
        "background_ppm": rec.background_ppm,
        "peak_ppm": pk,
        "peak_lla": list(pk_lla),
        "beams_used": rec.beams_used,
        "beams_outside": rec.beams_outside,
        "beams_blocked": rec.beams_blocked,
        "residual_rms_ppm_m": rec.residual_rms_ppm_m,
        "observed_voxels": int(rec.observed.sum()),
        "unknown_voxels": int(rec.support.sum()),
        "solve_s": rec.solve_s,
        "iterations": rec.iterations,
    }
    extra: dict = {"model_based": np.bool_(model_wind is not None)}
    if truth_cfg is not None:
        plume, true = truth_field(truth_cfg, world, beams.t_unix_s)
        m = truth_metrics(rec, true, world.voxel_m, plume.ppm_per_g_m3)
        summary.update(
            rmse_ppm=m["rmse_ppm"],
            correlation=m["correlation"],
            mass_recovery=m["mass_recovery"],
            truth_background_ppm=truth_cfg.background_ppm,
        )
        extra["true_excess_ppm"] = true.astype(np.float32)
        extra["sources_m"] = np.array([[s.north_m, s.east_m, s.up_m] for s in plume.sources])
        extra["sources_rate_g_s"] = np.array([s.rate_g_s for s in plume.sources])
    if out is not None:
        summary["field_file"] = str(save_field(out, rec, world, extra=extra))
    return summary


def emission(
    input_path: str | Path,
    *,
    world_path: str | Path | None = None,
    wind: WindConfig,
    method: Literal["auto", "inversion", "mass_balance", "model_mass_balance"] = "inversion",
    stability_known: bool = False,
    truth_path: str | Path | None = None,
    gas: GasConfig | None = None,
    rconfig: ReconstructConfig | None = None,
    fconfig: FluxConfig | None = None,
    wind_file: str | Path | None = None,
    use_run_record: bool = True,
    speed_given: bool = True,
    direction_given: bool = True,
) -> dict:
    """Emission rate by every method (`flux.estimate_emission`); the top-level numbers are those of
    `method` (`auto`: the model-based mass balance where the beams sample the cross-section, else
    the inversion - `FluxConfig.headline` "auto"). With a wind record (`wind_record_for`) the
    inversion follows its wander; `wind`'s speed / direction not given come from the record."""
    if speed_given and not (math.isfinite(wind.speed_mps) and wind.speed_mps > 0):
        raise GasError("wind speed must be > 0 m/s")
    world = load_world_for(input_path, world_path)
    beams = read_beams(input_path)
    record, record_path = wind_record_for(input_path, wind_file, use_run_record)
    wind = _mean_wind(wind, record, beams.t_unix_s, speed_given, direction_given)
    rconfig = rconfig or ReconstructConfig()
    gas = dataclasses.replace(gas or GasConfig(), wind=wind)
    system = build_system(beams, world, dilate_vox=rconfig.support_vox)
    rec = reconstruct_system(system, world, rconfig)
    if method == "auto":
        fconfig = dataclasses.replace(fconfig or FluxConfig(), headline="auto")
    est = estimate_emission(
        system,
        world,
        gas,
        wind,
        stability=wind.stability if stability_known else None,
        cfg=fconfig,
        rconfig=rconfig,
        rec=rec,
        wind_record=record,
    )
    inv = est["inversion"]
    estimates = {k: est[k] for k in ("inversion", "mass_balance", "model_mass_balance")}
    if method == "auto":
        value, ci, name = est["emission_g_s"], est["ci95_g_s"], est["method"]
    else:
        value, ci, name = estimates[method]["emission_g_s"], estimates[method]["ci95_g_s"], method
    out = {
        "emission_g_s": value,
        "ci95_g_s": ci,
        "method": name,
        "source_lla": inv["source_lla"],
        "source_north_m": inv["source_north_m"],
        "source_east_m": inv["source_east_m"],
        "source_height_m": inv["source_height_m"],
        "source_height_given": fconfig is not None and fconfig.source_height_m is not None,
        "stability": inv["stability"],
        "meander_deg": inv["meander_deg"],
        "direction_offset_deg": inv["direction_offset_deg"],
        "wind_speed_mps": wind.speed_mps,
        "wind_from_deg": wind.from_deg,
        "wind_record": record_path,
        "beams_used": rec.beams_used,
        "background_ppm": rec.background_ppm,
        "estimates": estimates,
    }
    if truth_path is not None:
        truth = load_gas_config(truth_path)
        q = sum(s.rate_g_s for s in truth.sources)
        out["true_emission_g_s"] = q
        out["relative_error"] = (value - q) / q if math.isfinite(value) else None
        for k in estimates:
            e = out["estimates"][k]["emission_g_s"]
            out["estimates"][k]["relative_error"] = (e - q) / q if math.isfinite(e) else None
    return out


def ingest_run(
    sensor_path: str | Path,
    run: str | Path,
    *,
    out: str | Path | None = None,
    force: bool = False,
    clock_offset_s: float | None = None,
    max_offset_s: float = 30.0,
    leader_sysid: int | None = None,
    follower_sysid: int | None = None,
) -> dict:
    """A sensor log joined with a run's (or a tlog's) positions, written as beams.csv."""
    from lfscan_cli.gas.ingest import ingest

    r = Path(run)
    tlog = r / "flight.tlog" if r.is_dir() else r
    if not tlog.is_file():
        raise GasError(f"{r} is neither a run folder with a flight.tlog nor a tlog file")
    target = Path(out) if out is not None else (r if r.is_dir() else r.parent) / "beams.csv"
    if target.exists() and not force:
        raise GasError(f"{target} exists; give -o for another file or --force to replace it")
    res = ingest(
        sensor_path,
        tlog,
        clock_offset_s=clock_offset_s,
        max_offset_s=max_offset_s,
        leader_sysid=leader_sysid,
        follower_sysid=follower_sysid,
    )
    write_beams(target, res.beams)
    return {
        "beams_file": str(target),
        "beams": len(res.beams),
        "readings": res.readings,
        "dropped_invalid": res.dropped_invalid,
        "dropped_outside_flight": res.dropped_outside,
        "clock_offset_s": res.clock_offset_s,
        "clock_offset_estimated": res.offset_estimated,
        "clock_offset_correlation": res.offset_correlation,
        "leader_sysid": res.leader_sysid,
        "follower_sysid": res.follower_sysid,
    }
