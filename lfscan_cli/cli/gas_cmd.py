"""`lfscan gas reconstruct | flux | ingest`: the methane field, the emission rate, real sensor logs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, info, print_json, print_kv

gas_app = typer.Typer(
    help="Methane from the pair's laser beams: reconstruct the 3D field, estimate the emission rate, "
    "turn a real sensor log into beams.\n\n"
    "\b\nExample:\n  lfscan gas reconstruct examples/gas/beams.csv --world examples/world.npz "
    "--truth examples/plume.toml",
    no_args_is_help=True,
    rich_markup_mode=None,
)

InputArg = Annotated[Path, typer.Argument(help="A run folder (its beams.csv) or a beams.csv file.")]
WorldOpt = Annotated[
    Path | None,
    typer.Option(
        "--world", help="World .npz the beams were flown in (default: the run folder's coverage.npz)."
    ),
]


def _fmt_lla(lla) -> str:
    return f"{lla[0]:.6f}, {lla[1]:.6f}, {lla[2]:.1f} m"


WindFileOpt = Annotated[
    Path | None,
    typer.Option(
        "--wind-file",
        help="A met station's wind record (CSV t_unix_s,from_deg,speed_mps; default: the run folder's wind.csv).",
    ),
]
NoWindFileOpt = Annotated[
    bool, typer.Option("--no-wind-file", help="Ignore the run folder's wind.csv: the mean wind only.")
]
SourceHeightOpt = Annotated[
    float | None,
    typer.Option(
        "--source-height-m",
        help="The release's height above the ground when known (a vent stack), m: the inversion holds "
        "it (default: searched at 0.5-10 m, then fitted).",
    ),
]


def _flux_config(source_height_m: float | None):
    from lfscan_cli.errors import ConfigError
    from lfscan_cli.gas.flux import FluxConfig

    if source_height_m is None:
        return FluxConfig()
    if not 0.0 <= source_height_m <= 500.0:
        raise ConfigError(
            f"--source-height-m must be in [0, 500] m above the ground, got {source_height_m:g}"
        )
    return FluxConfig(source_height_m=source_height_m)


@gas_app.command("reconstruct")
def reconstruct(
    beams: InputArg,
    world: WorldOpt = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Write the field here (.npz).")] = None,
    truth: Annotated[
        Path | None,
        typer.Option(help="The true plume ([gas] TOML): adds rmse_ppm, correlation, mass_recovery."),
    ] = None,
    smooth: Annotated[float, typer.Option(help="Smoothness weight (relative to the data weight).")] = 0.3,
    sparsity_sigma: Annotated[float, typer.Option(help="L1 weight in noise sigmas (keeps noise out).")] = 1.5,
    noise_ppm_m: Annotated[
        float | None, typer.Option(help="Beam noise, ppm*m (default: estimated from the beams).")
    ] = None,
    model_based: Annotated[
        bool,
        typer.Option(
            "--model-based",
            help="Fit the plume model first (needs --wind-speed-mps and --wind-from-deg, or a wind "
            "record) and use it as the prior: the beams correct it where they reach, it stands elsewhere.",
        ),
    ] = False,
    wind_speed_mps: Annotated[
        float | None, typer.Option("--wind-speed-mps", help="Mean wind speed (for --model-based), m/s.")
    ] = None,
    wind_from_deg: Annotated[
        float | None, typer.Option(help="Direction the wind blows FROM, degrees (for --model-based).")
    ] = None,
    stability: Annotated[
        str | None, typer.Option(help="Pasquill-Gifford class A-F for --model-based (default: fitted).")
    ] = None,
    wind_file: WindFileOpt = None,
    no_wind_file: NoWindFileOpt = False,
    source_height_m: SourceHeightOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Reconstruct the 3D excess-methane field on the world's voxels from all beams.

    A regularised inverse problem (non-negative field, smoothness, background estimated with it) on
    the voxels the beams cross and their neighbours. A run folder's field goes to RUN/field.npz
    unless -o says otherwise; for a beams file only with -o.

    \b
    Examples:
      lfscan gas reconstruct examples/gas/beams.csv --world examples/world.npz --truth examples/plume.toml
      lfscan gas reconstruct examples/gas/beams.csv --world examples/world.npz -o field.npz --json
    """
    from lfscan_cli.config import from_dict
    from lfscan_cli.gas.analysis import reconstruct_beams
    from lfscan_cli.gas.reconstruct import ReconstructConfig

    cfg = from_dict(
        ReconstructConfig,
        {"smooth": smooth, "sparsity_sigma": sparsity_sigma, "noise_ppm_m": noise_ppm_m},
        where="gas reconstruct",
    )
    from lfscan_cli.errors import ConfigError

    model_wind = None
    if no_wind_file and wind_file is not None:
        raise ConfigError("--wind-file and --no-wind-file contradict each other")
    if model_based:
        model_wind = _wind(
            1.0 if wind_speed_mps is None else wind_speed_mps,
            0.0 if wind_from_deg is None else wind_from_deg,
            10.0,
            "rural",
            stability,
        )
    elif (
        wind_speed_mps is not None
        or wind_from_deg is not None
        or stability is not None
        or wind_file
        or source_height_m is not None
    ):
        raise ConfigError(
            "--wind-speed-mps, --wind-from-deg, --wind-file, --stability and --source-height-m go with "
            "--model-based"
        )
    fconfig = _flux_config(source_height_m)
    if out is None and beams.is_dir():
        out = beams / "field.npz"
    s = reconstruct_beams(
        beams,
        world_path=world,
        truth_path=truth,
        out=out,
        config=cfg,
        model_wind=model_wind,
        stability_known=stability is not None,
        fconfig=fconfig,
        wind_file=wind_file,
        use_run_record=not no_wind_file,
        speed_given=wind_speed_mps is not None,
        direction_given=wind_from_deg is not None,
    )
    if json_out:
        print_json(s)
        return
    rows = [
        ("reconstruction", s["reconstruction"]),
        ("background", f"{s['background_ppm']:.4f} ppm"),
        ("peak excess", f"{s['peak_ppm']:.3f} ppm"),
        ("peak at", _fmt_lla(s["peak_lla"])),
        ("beams used", s["beams_used"]),
        ("beams dropped (outside / blocked)", f"{s['beams_outside']} / {s['beams_blocked']}"),
        ("residual rms", f"{s['residual_rms_ppm_m']:.3f} ppm*m"),
        ("voxels crossed / solved", f"{s['observed_voxels']} / {s['unknown_voxels']}"),
        ("solve time", f"{s['solve_s']:.2f} s"),
    ]
    if "model_emission_g_s" in s:
        rows += [
            ("prior: fitted plume", f"{s['model_emission_g_s']:.4g} g/s, class {s['model_stability']}"),
            ("prior source", _fmt_lla(s["model_source_lla"])),
            ("wind record", s["wind_record"] or "none (the mean wind only)"),
        ]
    if "correlation" in s:
        rows += [
            ("rmse vs truth", f"{s['rmse_ppm']:.4f} ppm"),
            ("correlation vs truth", s["correlation"]),
            ("mass recovery", s["mass_recovery"]),
        ]
    print_kv("gas field", rows)
    if "field_file" in s:
        info(f"wrote {s['field_file']}")


_METHODS = ("auto", "inversion", "mass-balance", "model-mass-balance")


def _wind(speed_mps: float, from_deg: float, reference_height_m: float, terrain: str, stability: str | None):
    from lfscan_cli.config import from_dict
    from lfscan_cli.errors import GasError
    from lfscan_cli.gas.config import WindConfig

    if not speed_mps > 0:
        raise GasError(
            f"--wind-speed-mps must be > 0 (a mass balance and a plume need wind), got {speed_mps:g}"
        )
    table = {
        "speed_mps": speed_mps,
        "from_deg": from_deg,
        "reference_height_m": reference_height_m,
        "terrain": terrain,
    }
    if stability is not None:
        table["stability"] = stability.upper()
    return from_dict(WindConfig, table, where="wind")


@gas_app.command("flux")
def flux(
    beams: InputArg,
    wind_speed_mps: Annotated[
        float | None,
        typer.Option(
            "--wind-speed-mps",
            "--wind-speed-m-s",
            help="Mean wind speed at the reference height, m/s (default: the wind record's mean).",
        ),
    ] = None,
    wind_from_deg: Annotated[
        float | None,
        typer.Option(
            help="Direction the wind blows FROM, degrees from north (default: the wind record's mean)."
        ),
    ] = None,
    wind_file: WindFileOpt = None,
    no_wind_file: NoWindFileOpt = False,
    world: WorldOpt = None,
    reference_height_m: Annotated[float, typer.Option(help="Height of the wind measurement, m.")] = 10.0,
    stability: Annotated[
        str | None, typer.Option(help="Pasquill-Gifford class A-F (default: chosen by the inversion's fit).")
    ] = None,
    terrain: Annotated[str, typer.Option(help="Dispersion coefficients: rural or urban.")] = "rural",
    method: Annotated[
        str,
        typer.Option(
            help="Headline estimate: inversion (default), auto (the model-based mass balance where the "
            "beams sample the cross-section, else the inversion), mass-balance or model-mass-balance."
        ),
    ] = "inversion",
    truth: Annotated[
        Path | None, typer.Option(help="The true plume ([gas] TOML): adds each method's relative error.")
    ] = None,
    source_height_m: SourceHeightOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Emission rate of the plume the beams saw: mass balance and source inversion.

    Mass balance: the flux (wind x excess) through the cross-sections downwind of the plume's peak
    that the beams span. Inversion: source position and rate by least squares on the Gaussian plume
    with this wind. Model-based mass balance: the flux of the fitted plume corrected by the beams
    where they sample it. All are shown; the headline (emission_g_s, ci95_g_s, method) is the
    inversion (--method picks another; auto: the model-based mass balance where the beams hold half
    the plume's flux, else the inversion). The 95 % interval adds a model error to the bootstrap's.
    A met station's record of the wind (--wind-file, or the run folder's wind.csv: columns t_unix_s,
    from_deg, speed_mps) turns each beam's plume to that moment's wind, and gives the mean wind when
    --wind-speed-mps / --wind-from-deg are not given.

    \b
    Examples:
      lfscan gas flux examples/gas/beams.csv --world examples/world.npz --wind-speed-mps 4 --wind-from-deg 270
      lfscan gas flux examples/gas/beams.csv --world examples/world.npz --wind-speed-mps 4 --wind-from-deg 270 --stability D --json
      lfscan gas flux examples/gas/beams.csv --world examples/world.npz --wind-file examples/gas/wind.csv
    """
    from lfscan_cli.errors import ConfigError
    from lfscan_cli.gas.analysis import emission

    if method not in _METHODS:
        raise ConfigError(f"--method must be one of {', '.join(_METHODS)}, got {method!r}")
    wind = _wind(
        1.0 if wind_speed_mps is None else wind_speed_mps,
        0.0 if wind_from_deg is None else wind_from_deg,
        reference_height_m,
        terrain,
        stability,
    )
    if no_wind_file and wind_file is not None:
        raise ConfigError("--wind-file and --no-wind-file contradict each other")
    fconfig = _flux_config(source_height_m)
    s = emission(
        beams,
        world_path=world,
        wind=wind,
        method=method.replace("-", "_"),
        stability_known=stability is not None,
        truth_path=truth,
        fconfig=fconfig,
        wind_file=wind_file,
        use_run_record=not no_wind_file,
        speed_given=wind_speed_mps is not None,
        direction_given=wind_from_deg is not None,
    )
    if json_out:
        print_json(s)
        return
    inv, mb = s["estimates"]["inversion"], s["estimates"]["mass_balance"]

    def ci(c) -> str:
        return "-" if c[0] is None else f"[{c[0]:.3g}, {c[1]:.3g}]"

    mbm = s["estimates"]["model_mass_balance"]
    rows = [
        (f"headline ({s['method']})", f"{s['emission_g_s']:.4g} g/s", ci(s["ci95_g_s"])),
        ("inversion", f"{inv['emission_g_s']:.4g} g/s", ci(inv["ci95_g_s"])),
        ("mass balance (model-based field)", f"{mbm['emission_g_s']:.4g} g/s", ci(mbm["ci95_g_s"])),
        ("mass balance (tomographic field)", f"{mb['emission_g_s']:.4g} g/s", ci(mb["ci95_g_s"])),
    ]
    if truth is not None:
        rows.append(("truth", f"{s['true_emission_g_s']:.4g} g/s", ""))
    from lfscan_cli.cli.common import print_table

    print_table("emission rate", ["method", "estimate", "95% CI"], rows)
    print_kv(
        None,
        [
            ("source (inversion)", _fmt_lla(s["source_lla"])),
            (
                "source height above ground",
                f"{s['source_height_m']:.1f} m" + (" (given)" if source_height_m is not None else ""),
            ),
            ("stability", s["stability"]),
            ("mean wind", f"{s['wind_speed_mps']:.2f} m/s from {s['wind_from_deg']:.1f} deg"),
            ("wind record", s["wind_record"] or "none (the mean wind only)"),
            ("wind direction offset (fitted)", f"{s['direction_offset_deg']:+.1f} deg"),
            ("cross-sections used (mass balance)", mb["slabs_used"]),
            ("beams used", s["beams_used"]),
        ],
    )


@gas_app.command("ingest")
def ingest(
    sensor: Annotated[Path, typer.Argument(help="Sensor log CSV with columns t_unix_s and ppm_m.")],
    run: Annotated[Path, typer.Argument(help="The flight's run folder (its flight.tlog), or a tlog file.")],
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Beams file (default RUN/beams.csv).")
    ] = None,
    clock_offset_s: Annotated[
        float | None, typer.Option(help="Tlog time minus sensor time, s (default: estimated).")
    ] = None,
    max_offset_s: Annotated[float, typer.Option(help="Largest clock offset the estimate tries, s.")] = 30.0,
    leader_sysid: Annotated[int | None, typer.Option(help="Leader system id (default: the lower).")] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing beams file.")] = False,
    json_out: JsonOpt = False,
) -> None:
    """Join a real sensor log with the vehicles' positions from the run's tlog into beams.csv.

    Each reading gets both vehicles' positions (GLOBAL_POSITION_INT, interpolated) at its time on
    the tlog's clock. The sensor's clock offset is given, or estimated from the readings' following
    of the beam length (background air reads background ppm x length).

    \b
    Examples:
      lfscan gas ingest examples/gas/sensor.csv examples/gas/flight.tlog -o beams.csv
      lfscan gas ingest examples/gas/sensor.csv examples/gas/flight.tlog -o beams.csv --clock-offset-s 2.5 --json
    """
    from lfscan_cli.gas.analysis import ingest_run

    s = ingest_run(
        sensor,
        run,
        out=out,
        force=force,
        clock_offset_s=clock_offset_s,
        max_offset_s=max_offset_s,
        leader_sysid=leader_sysid,
        follower_sysid=follower_sysid,
    )
    if json_out:
        print_json(s)
        return
    how = "estimated" if s["clock_offset_estimated"] else "given"
    extra = f" (correlation {s['clock_offset_correlation']:.2f})" if s["clock_offset_estimated"] else ""
    print_kv(
        "ingest",
        [
            ("beams written", s["beams"]),
            ("sensor readings", s["readings"]),
            (
                "dropped: invalid / outside the flight",
                f"{s['dropped_invalid']} / {s['dropped_outside_flight']}",
            ),
            ("clock offset", f"{s['clock_offset_s']:+.3f} s {how}{extra}"),
            ("leader / follower system", f"{s['leader_sysid']} / {s['follower_sysid']}"),
        ],
    )
    info(f"wrote {s['beams_file']}")


def register(app: typer.Typer) -> None:
    """Add the `gas` command group to the lfscan app."""
    app.add_typer(gas_app, name="gas")
