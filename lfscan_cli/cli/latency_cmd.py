"""`lfscan latency LOG...`: the follower's lag behind the leader, from flight logs."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, fmt, info, print_json, print_kv, print_table


def latency(
    logs: Annotated[
        list[Path],
        typer.Argument(
            help="A tlog with both vehicles, LEADER FOLLOWER logs (tlog or .bin), or a flight run folder."
        ),
    ],
    leader_sysid: Annotated[
        int | None, typer.Option(help="Leader system id (default: lower of two, or the run's).")
    ] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id.")] = None,
    source: Annotated[
        str | None,
        typer.Option(
            help="Velocity source: gpi (GLOBAL_POSITION_INT), lpn (LOCAL_POSITION_NED), xkf1 (XKF1 core 0, .bin); "
            "or LEADER,FOLLOWER like xkf1,gpi. Default: xkf1 for .bin, gpi for tlogs."
        ),
    ] = None,
    resample_dt: Annotated[
        float, typer.Option("--resample-dt-s", "--resample-dt", help="Spline resampling step, s.")
    ] = 0.02,
    min_shift: Annotated[
        float, typer.Option("--min-shift-s", "--min-shift", help="First follower shift of the sweep, s.")
    ] = 0.0,
    max_shift: Annotated[
        float, typer.Option("--max-shift-s", "--max-shift", help="Last follower shift of the sweep, s.")
    ] = 3.0,
    shift_step: Annotated[
        float, typer.Option("--shift-step-s", "--shift-step", help="Shift sweep step, s.")
    ] = 0.005,
    refine: Annotated[
        bool, typer.Option("--refine/--no-refine", help="Parabolic sub-step refinement.")
    ] = True,
    horizontal: Annotated[
        bool, typer.Option("--horizontal/--3d", help="Speed from north/east only, or the 3D norm.")
    ] = False,
    max_gap: Annotated[
        float, typer.Option("--max-gap-s", "--max-gap", help="Leave out sample gaps longer than this, s.")
    ] = 1.0,
    min_compare: Annotated[
        float, typer.Option("--min-compare-s", "--min-compare", help="Least span compared at every shift, s.")
    ] = 5.0,
    bootstrap: Annotated[
        int, typer.Option("--bootstrap", help="Bootstrap replicates for the CI (0: off).")
    ] = 400,
    block: Annotated[float, typer.Option("--block-s", "--block", help="Bootstrap block length, s.")] = 5.0,
    seed: Annotated[int, typer.Option("--seed", help="Bootstrap random seed.")] = 0,
    flat_depth: Annotated[
        float, typer.Option("--flat-depth", help="Flag flat below this depth 1-min/median.")
    ] = 0.2,
    flat_nmae: Annotated[
        float, typer.Option("--flat-nmae", help="Flag flat above this MAE_min/MAD(leader).")
    ] = 1.0,
    flat_ci: Annotated[
        float, typer.Option("--flat-ci-s", "--flat-ci", help="Flag flat when the CI is wider than this, s.")
    ] = 0.5,
    events: Annotated[
        Path | None, typer.Option(help="events.jsonl for the propagation (default: the run folder's).")
    ] = None,
    target_change: Annotated[
        float,
        typer.Option(
            "--target-change-m", "--target-change", help="Propagation: follower target moved this far, m."
        ),
    ] = 0.15,
    act_speed: Annotated[
        float,
        typer.Option(
            "--act-speed-m-s", "--act-speed", help="Propagation: follower acts at this velocity rise, m/s."
        ),
    ] = 0.15,
    offset_s: Annotated[
        float | None,
        typer.Option(
            "--offset-s",
            help="Add this many seconds to the follower's times (its clock runs behind the leader's).",
        ),
    ] = None,
    clock_tlog: Annotated[
        Path | None,
        typer.Option(
            "--clock-tlog",
            help="A tlog of the same flight: put DataFlash logs on its clock (SITL GPS time is per instance).",
        ),
    ] = None,
    whole_flight: Annotated[
        bool,
        typer.Option(
            "--whole-flight", help="Run folder: compare take-off and landing too, not only the mission."
        ),
    ] = False,
    json_out: JsonOpt = False,
) -> None:
    """Measure how far the follower lags behind the leader (the paper's speed-shift method).

    Both speeds are cubic-spline resampled every 20 ms on their common span, the follower is shifted
    0..3 s in 5 ms steps, and the shift with the least mean absolute speed difference is the lag;
    refined between steps, with a block-bootstrap 95 % interval and flags for a flat curve (no
    following) or a minimum on the sweep's edge. A flight run folder also gives the command
    propagation and the lag composition.

    \b
    Examples:
      lfscan latency runs/fly-20261213-165029
      lfscan latency flight.tlog --leader-sysid 1 --follower-sysid 2
      lfscan latency leader.bin follower.bin --json
      lfscan latency leader.bin follower.tlog --source xkf1,gpi --max-shift-s 5
      lfscan latency sitl0.BIN sitl1.BIN --clock-tlog flight.tlog
    """
    from lfscan_cli.analysis.latency import LatencyConfig, latency_from_logs
    from lfscan_cli.analysis.propagation import PropagationConfig

    cfg = LatencyConfig(
        resample_dt_s=resample_dt,
        min_shift_s=min_shift,
        max_shift_s=max_shift,
        shift_step_s=shift_step,
        refine=refine,
        horizontal_only=horizontal,
        max_gap_s=max_gap,
        min_compare_s=min_compare,
        bootstrap_n=bootstrap,
        bootstrap_block_s=block,
        bootstrap_seed=seed,
        flat_depth_min=flat_depth,
        flat_nmae_max=flat_nmae,
        flat_ci_width_max_s=flat_ci,
    )
    pcfg = PropagationConfig(target_change_m=target_change, act_speed_m_s=act_speed)
    _check_options(cfg, pcfg)
    res = latency_from_logs(
        list(logs),
        leader_sysid=leader_sysid,
        follower_sysid=follower_sysid,
        source=source,
        config=cfg,
        events=events,
        propagation_config=pcfg,
        mission_only=not whole_flight,
        offset_s=offset_s,
        clock_tlog=clock_tlog,
    )
    if json_out:
        doc = res.to_dict()
        mode = _follower_mode(logs)
        if mode is not None:
            doc["follower_mode"] = mode
        print_json(doc)
        return
    lo, hi = res.ci95_s
    ci = f"{lo:.3f} .. {hi:.3f} s" if math.isfinite(lo) else "-"
    print_kv(
        "follower latency",
        [
            ("latency", f"{res.latency_s:.3f} s"),
            ("95 % interval", ci),
            ("verdict", res.verdict),
            ("flat", res.flat),
            ("edge", res.edge),
            ("MAE at minimum", f"{res.mae_at_min:.4f} m/s"),
            ("MAE at zero shift", f"{res.mae_at_zero:.4f} m/s"),
            ("depth / nmae", f"{res.depth:.3f} / {res.nmae:.3f}"),
            (
                "overlap",
                f"{res.overlap_s:.1f} s (compared {res.compared_s:.1f} s)"
                + (" of the mission" if res.window_unix_s is not None else ""),
            ),
            (
                "leader",
                f"sysid {res.leader_sysid} {res.leader.get('message')} ({Path(res.leader['path']).name})",
            ),
            (
                "follower",
                f"sysid {res.follower_sysid} {res.follower.get('message')} ({Path(res.follower['path']).name})",
            ),
        ],
    )
    rows = []
    for role in ("leader", "follower"):
        u = res.update_interval_s[role]
        rows.append(
            (
                role,
                u["message"],
                u["clock"],
                u["n"],
                _num(u["median_s"] * 1e3),
                _num(u["mean_s"] * 1e3),
                _num(u["p95_s"] * 1e3),
                _num(u["hz"], 2),
            )
        )
    print_table(
        "update interval", ["vehicle", "message", "clock", "n", "median ms", "mean ms", "p95 ms", "Hz"], rows
    )
    if res.propagation is not None:
        p = res.propagation
        print_kv(
            "command propagation",
            [
                ("leader sample -> command sent (median)", _ms(p["sample_to_send"]["median_s"])),
                ("command sent -> vehicle acts (median)", _ms(p["command_to_act"]["median_s"])),
                ("  measured on", f"{p['command_to_act']['source']} (n={p['command_to_act']['n']})"),
                ("propagation", _ms(p["propagation_s"])),
                (
                    "follower's first visible reaction",
                    f"{_ms(p['follower_visible_reaction']['median_s'])} after the command "
                    f"({p['steps_measured']} of {p['steps_total']} leader steps)",
                ),
                ("leader reaction to its steps", _ms(p["leader_reaction"]["median_s"])),
                ("follower command rate", f"{fmt(p['command_rate_hz'])} Hz"),
            ],
        )
    if res.composition is not None:
        title, rows, note = composition_rows(res, _follower_mode(logs))
        print_table(title, ["part", "time", "share"], rows)
        if note:
            info(note)
    for w in res.warnings:
        info(f"warning: {w}")


# Config field -> the option a user types, so a bad value is named as it was typed.
OPTION_OF_FIELD = {
    "resample_dt_s": "--resample-dt-s",
    "min_shift_s": "--min-shift-s",
    "max_shift_s": "--max-shift-s",
    "shift_step_s": "--shift-step-s",
    "max_gap_s": "--max-gap-s",
    "min_compare_s": "--min-compare-s",
    "bootstrap_n": "--bootstrap",
    "bootstrap_block_s": "--block-s",
    "bootstrap_seed": "--seed",
    "flat_depth_min": "--flat-depth",
    "flat_nmae_max": "--flat-nmae",
    "flat_ci_width_max_s": "--flat-ci-s",
    "target_change_m": "--target-change-m",
    "act_speed_m_s": "--act-speed-m-s",
}


def _check_options(*configs: object) -> None:
    """Validate the configs built from the options; errors name the options, not the fields."""
    import re

    from lfscan_cli.errors import ConfigError

    for c in configs:
        try:
            c.validate()  # type: ignore[attr-defined]
        except ConfigError as e:
            msg = re.sub(r"\b(" + "|".join(OPTION_OF_FIELD) + r")\b", lambda m: OPTION_OF_FIELD[m[1]], str(e))
            raise ConfigError(msg) from None


def _follower_mode(logs: list[Path]) -> str | None:
    """The follower mode of a flight run folder (its summary.json), None for bare logs."""
    import json

    if len(logs) != 1 or not logs[0].is_dir():
        return None
    try:
        mode = json.loads((logs[0] / "summary.json").read_text()).get("follower_mode")
    except (OSError, ValueError, AttributeError):
        return None
    return mode if isinstance(mode, str) else None


def composition_rows(res: object, mode: str | None) -> tuple[str, list[tuple[str, str, str]], str]:
    """The lag composition as (title, rows, note) for the table.

    A mirroring follower starts only after the leader's motion shows in its telemetry, so command
    propagation and the leader's update interval are in series with the lag and the remainder is
    the follower's own response. A predictive follower is commanded from the leader's target when
    the leader is (feed-forward): its command path runs in parallel with the leader's, so the lag is
    the difference of the two paths (plus dynamics), and "total minus propagation" would come out
    negative. That case gets its own rows, built from the same measurements.
    """
    comp = res.composition  # type: ignore[attr-defined]
    total = float(comp[0]["seconds"])

    def share(v: float) -> str:
        return f"{v / total * 100:.0f} %" if math.isfinite(v) and total > 0 else "-"

    prop = res.propagation  # type: ignore[attr-defined]
    if mode == "predictive" and prop is not None:
        follower_s = float(prop["command_to_act"]["median_s"])
        leader_s = float(prop["leader_reaction"]["median_s"])
        diff = follower_s - leader_s
        rest = total - diff if math.isfinite(diff) else float("nan")
        rows = [
            (comp[0]["part"], _ms(total), share(total)),
            ("follower: command sent -> acts (median)", _ms(follower_s), "parallel"),
            ("leader: command sent -> acts (median)", _ms(leader_s), "parallel"),
            ("follower path minus leader path", _ms(diff), "-"),
            ("remainder (flight dynamics)", _ms(rest), "-"),
        ]
        note = (
            "note: predictive follower - its commands are sent with the leader's, so propagation and "
            "the leader's update interval are not in series with the lag; the lag is the difference "
            "of the two command paths plus dynamics (a mirror-mode breakdown would leave a negative "
            "'unexplained')"
        )
        return "lag composition (predictive follower: parallel command paths)", rows, note
    rows = [(c["part"], _ms(c["seconds"]), share(float(c["seconds"]))) for c in comp]
    note = ""
    unexplained = float(comp[-1]["seconds"])
    if math.isfinite(unexplained) and unexplained < 0:
        note = (
            "note: 'unexplained' is negative - the measured parts add up to more than the lag, so they "
            "overlap rather than follow each other (a follower commanded ahead of the leader's "
            "telemetry, e.g. predictive mode, or a propagation measured on other moves than the lag)"
        )
    return "lag composition", rows, note


def _num(v: float, digits: int = 1) -> str:
    return f"{v:.{digits}f}" if math.isfinite(v) else "-"


def _ms(v: float) -> str:
    return f"{v * 1e3:.1f} ms" if math.isfinite(v) else "-"


def register(app: typer.Typer) -> None:
    app.command("latency")(latency)
