"""`lfscan fly`, `lfscan orbit`, `lfscan rtl`: fly the pair, rotate the follower, bring both home.

Thin: parse the options into a `FlyRequest` (lfscan_cli/flight/request.py checks them all), call
`flight.fly.fly`, add the lag from the analysis layer (as `lfscan latency RUN` computes it), render.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from lfscan_cli.cli.common import JsonOpt, confirm, info, is_terminal, print_json, print_kv, progress
from lfscan_cli.cli.signals import on_signals
from lfscan_cli.errors import ConfigError, FlightError
from lfscan_cli.flight.request import BASELINES, default_policy_dir  # noqa: F401 - re-exported for callers


class FollowerMode(StrEnum):
    mirror = "mirror"
    predictive = "predictive"


Baseline = StrEnum("Baseline", {b: b for b in BASELINES})  # type: ignore[misc]

DebugOpt = Annotated[bool, typer.Option("--debug", help="Show a traceback on errors (anywhere on the line).")]
SigningKeyOpt = Annotated[
    Path | None,
    typer.Option(
        "--signing-key",
        help="MAVLink 2 signing key file (64 hex digits or passphrase:TEXT); default $LFSCAN_SIGNING_KEY. "
        "Every frame sent is signed, unsigned or badly signed frames received are ignored and counted.",
    ),
]
ForceOpt = Annotated[
    bool,
    typer.Option("--force", help="Use a non-empty --out folder, replacing a previous flight's files there."),
]


@contextmanager
def safe_stop() -> Iterator[threading.Event]:
    """Ctrl-C or SIGTERM sets the event (the flight returns both vehicles, then exits 130) instead of killing it."""
    stop = threading.Event()

    def handler(signum: int) -> None:
        if not stop.is_set():
            info("lfscan: stopping - both vehicles return to launch and land (this takes a moment)")
        else:
            info("lfscan: already returning to launch; waiting for both vehicles to land")
        stop.set()

    with on_signals(handler):
        yield stop


_safe_stop = safe_stop  # the name older callers and tests use


def _venv_lfscan() -> str:
    """How to run lfscan again from here: `lfscan` when that is this one on the PATH, else the path of
    this one (e.g. `.venv/bin/lfscan` after the README's install, which does not activate the venv)."""
    import shutil
    import sys

    me = Path(sys.argv[0]) if sys.argv and sys.argv[0] else None
    if me is None or me.name != "lfscan":
        return ".venv/bin/lfscan"  # run as `python -m lfscan_cli`: the README's install puts it there
    try:
        on_path = shutil.which("lfscan")
        if on_path is not None and Path(on_path).resolve() == me.resolve():
            return "lfscan"
        return str(me.resolve().relative_to(Path.cwd().resolve()))
    except (OSError, ValueError):
        return str(me)


def _render(summary: dict[str, Any], json_out: bool) -> None:
    if json_out:
        print_json(summary)
        return
    loop = summary.get("loop_latency", {})
    veh = summary.get("vehicles", {})
    lag = summary.get("follower_lag_s")
    pairs = [
        ("run folder", summary.get("run_dir")),
        ("end", f"{summary.get('end_reason')}: {summary.get('message')}"),
        ("steps", summary.get("steps")),
        ("coverage", f"{100 * float(summary.get('coverage', 0.0)):.1f} %"),
        ("follower mode", summary.get("follower_mode")),
        (
            "follower lag",
            f"{lag:.3f} s" if isinstance(lag, float) else f"- ({summary.get('follower_lag_verdict') or ''})",
        ),
        (
            "own loop latency",
            f"median {loop.get('median_ms') or float('nan'):.2f} ms, p95 {loop.get('p95_ms') or float('nan'):.2f} ms "
            f"(paper: {loop.get('paper_command_propagation_ms', 70.0):g} ms command propagation)",
        ),
        ("landed and disarmed", summary.get("landed")),
        ("duration", f"{float(summary.get('duration_s', 0.0)):.1f} s"),
        ("targets outside volume", summary.get("targets_audit", {}).get("outside_volume")),
    ]
    for role in ("leader", "follower"):
        v = veh.get(role)
        if isinstance(v, dict):
            pairs.append(
                (
                    f"{role} (sys {v.get('sysid')})",
                    f"{v.get('mode')}, {v.get('distance_from_launch_m', float('nan')):.2f} m from launch",
                )
            )
    for name, st in (summary.get("links") or {}).items():
        if isinstance(st, dict) and (st.get("refused") or st.get("signed")):
            pairs.append(
                (
                    f"{name} link",
                    f"{st.get('refused', 0)} frames/datagrams refused"
                    + (f", other autopilots {st['other_autopilots']}" if st.get("other_autopilots") else "")
                    + (", signed" if st.get("signed") else ""),
                )
            )
    print_kv("lfscan fly", pairs)
    exe = _venv_lfscan()
    run = summary.get("run_dir")
    info(f"run folder: {run}  (next: {exe} latency {run}; {exe} plot {run})")


# Events worth a line in a pipe (warnings); on a terminal every progress event gets one.
_WARN_EVENTS = {
    "link_lost": lambda e: (
        f"warning: {e.get('role')} link lost ({e.get('silent_s')} s silent); the other holds"
    ),
    "link_restored": lambda e: f"{e.get('role')} link back after {e.get('lost_s')} s",
    "rtl_failed": lambda e: (
        f"warning: {e.get('role')} refused RTL ({e.get('reason')}); landing it where it is"
    ),
    "land_failed": lambda e: f"warning: {e.get('role')} could not be switched to LAND: {e.get('reason')}",
    "hold_failed": lambda e: f"warning: {e.get('role') or 'vehicle'} could not hold: {e.get('reason')}",
    "not_landed": lambda e: (
        f"warning: the {e.get('role')} (sys {e.get('sysid')}) did not report landed and disarmed"
    ),
    "link_junk": lambda e: (
        f"warning: {e.get('role')} link: {e.get('refused')} frames/datagrams refused so far "
        f"(junk {e.get('junk_datagrams')}, bad CRC {e.get('bad_crc_frames')}, other systems {e.get('foreign_frames')}, "
        f"unsigned {e.get('unsigned_frames')}, bad signature {e.get('bad_signature_frames')}"
        + (f", other autopilots {e.get('other_autopilots')}" if e.get("other_autopilots") else "")
        + f"); commands go only to {e.get('peer') or 'the vehicle'}"
    ),
    "log_write_failed": lambda e: (
        f"warning: writing {e.get('what')} failed ({e.get('reason')}): both vehicles return to launch"
    ),
    "gcs_failsafe_off": lambda e: (
        f"warning: the {e.get('role')} (sys {e.get('sysid')}) has no GCS failsafe (FS_GCS_ENABLE "
        f"{e.get('fs_gcs_enable')}): flying anyway (--no-gcs-failsafe-ok); it hovers if lfscan dies"
    ),
    "sim_clock_slow": lambda e: f"warning: {e.get('message')}",
    "sim_clock_ok": lambda e: f"{e.get('message')}",
    "gcs_failsafe_unavailable": lambda e: (
        f"warning: could not switch the {e.get('role')}'s GCS failsafe on: {e.get('reason')}"
    ),
}


def _event_line(ev: dict, max_steps: int, terminal: bool) -> str | None:
    """One readable line for an event, or None when it is not shown (pipes get warnings only)."""
    kind = str(ev.get("kind"))
    if kind in _WARN_EVENTS:
        return _WARN_EVENTS[kind](ev)
    if not terminal:
        return None
    if kind == "sitl_starting":
        return f"starting {e_n(ev)} ArduPilot SITL instances ({ev.get('binary')})"
    if kind == "connecting":
        return f"waiting for the {ev.get('role')}'s heartbeat on {ev.get('url')}"
    if kind == "waiting":
        return f"{ev.get('role')} (sys {ev.get('sysid')}): waiting for {ev.get('what')}"
    if kind == "connected":
        return f"connected: leader sys {ev.get('leader_sysid')}, follower sys {ev.get('follower_sysid')}"
    if kind == "takeoff":
        return f"{ev.get('role')} taking off to {float(ev.get('rel_alt_m') or 0.0):.1f} m"
    if kind == "mission_start":
        return f"mission started (up to {max_steps} steps)"
    if kind == "step":
        cov = 100.0 * float(ev.get("coverage") or 0.0)
        return (
            f"step {int(ev.get('step', 0)) + 1}/{max_steps} {ev.get('action')} "
            f"coverage {cov:.1f}% (+{ev.get('new_voxels')} voxels)"
        )
    if kind == "shield_override":
        return f"step {int(ev.get('step', 0)) + 1}: shield replaced {ev.get('chosen')} by {ev.get('flown')}"
    if kind == "mission_end":
        return f"mission ended ({ev.get('reason')}): both return to launch"
    if kind == "landed":
        return f"{ev.get('role')} (sys {ev.get('sysid')}) landed and disarmed"
    return None


def e_n(ev: dict) -> str:
    return str(ev.get("vehicles", 2))


def _event_printer(max_steps: int, terminal: bool):
    def on_event(ev: dict) -> None:
        line = _event_line(ev, max_steps, terminal)
        if line is not None:
            info(f"[{time.strftime('%H:%M:%S')}] {line}" if terminal else f"lfscan: {line}")

    return on_event


def fly(
    sitl: Annotated[
        bool, typer.Option("--sitl", help="Start the embedded simulator with two copters and fly them.")
    ] = False,
    sitl_binary: Annotated[
        Path | None,
        typer.Option(
            "--sitl-binary",
            help="With --sitl: launch two ArduPilot arducopter SITL instances from this binary.",
        ),
    ] = None,
    leader: Annotated[
        str | None,
        typer.Option(
            "--leader", help="Leader connection URL, e.g. udpin://0.0.0.0:14540 or tcpout://host:5760."
        ),
    ] = None,
    follower: Annotated[str | None, typer.Option("--follower", help="Follower connection URL.")] = None,
    leader_sysid: Annotated[
        int | None,
        typer.Option(help="Leader MAVLink system id (default: the one autopilot heard on its link)."),
    ] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower MAVLink system id.")] = None,
    yes: Annotated[
        bool, typer.Option("--yes", "-y", help="Do not ask for confirmation before flying real vehicles.")
    ] = False,
    policy: Annotated[
        Path | None, typer.Option("--policy", help="Policy folder (default: the shipped policies/default).")
    ] = None,
    baseline: Annotated[
        Baseline | None,
        typer.Option("--baseline", help="Fly a rule-based policy instead."),
    ] = None,
    seed: Annotated[
        int, typer.Option("--seed", help="World seed (generated world) and launch pick (--sitl).")
    ] = 0,
    world: Annotated[
        Path | None, typer.Option("--world", help="World .npz file instead of a generated one.")
    ] = None,
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", help="Mission steps before both return (default 40).")
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Run folder (default runs/fly-YYYYmmdd-HHMMSS); must be new or empty."),
    ] = None,
    force: ForceOpt = False,
    follower_mode: Annotated[
        FollowerMode | None,
        typer.Option(
            "--follower-mode", help="mirror (leader position + offset, as the paper) or predictive (default)."
        ),
    ] = None,
    response_delay_s: Annotated[
        float | None,
        typer.Option(
            "--response-delay-s", help="Embedded simulator: motion commands act after this delay, s."
        ),
    ] = None,
    signing_key: SigningKeyOpt = None,
    gcs_out: Annotated[
        str | None,
        typer.Option(
            "--gcs-out",
            help="Copy every frame of both vehicles to a ground station, read-only: udp:HOST:PORT "
            "(QGroundControl listens on udp:127.0.0.1:14550). Nothing it sends reaches a vehicle.",
        ),
    ] = None,
    no_gcs_failsafe_ok: Annotated[
        bool,
        typer.Option(
            "--no-gcs-failsafe-ok",
            help="Fly real vehicles whose GCS failsafe (FS_GCS_ENABLE) is off: if lfscan died they would hover.",
        ),
    ] = False,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML with [flight], [safety], [sim], [env], [world] tables; unknown keys are errors. "
            "A policy flies with the env it was trained with: [env]/[world] values that differ from it "
            "are refused (they apply with --baseline).",
        ),
    ] = None,
    continue_run: Annotated[
        Path | None,
        typer.Option(
            "--continue",
            help="Campaign: start from this earlier run's measured voxels (same world); the new run names it.",
        ),
    ] = None,
    gas: Annotated[
        Path | None,
        typer.Option(
            "--gas",
            help="Plume TOML ([gas], examples/plume.toml): write the laser's beams.csv as it flies; a policy "
            "that observes gas (policies/plume) gets its gas features from these beams and [gas.wind].",
        ),
    ] = None,
    pairs: Annotated[
        int,
        typer.Option(
            "--pairs",
            help="With --sitl: fly this many pairs at once on one shared map (leader of pair p = system 2p-1).",
        ),
    ] = 1,
    json_out: JsonOpt = False,
    debug: DebugOpt = False,
) -> int:
    """Fly the leader-follower pair with the policy in the loop; both return to launch at the end.

    Every way out (end, error, link loss, low battery, Ctrl-C or SIGTERM) returns both vehicles to
    launch at staggered altitudes and waits for them to land and disarm; exit 0, 1 (error) or 130
    (interrupted). Progress lines go to stderr on a terminal; in a pipe only warnings do.
    The run folder holds flight.tlog, events.jsonl, coverage.npz and summary.json.

    \b
    Examples:
      lfscan fly --sitl
      lfscan fly --sitl --baseline lawnmower --max-steps 20 --follower-mode mirror
      lfscan fly --sitl --sitl-binary ../shared/ardupilot/arducopter --max-steps 10
      lfscan fly --leader udpin://0.0.0.0:14550 --follower udpin://0.0.0.0:14560 --world site.npz
      lfscan fly --sitl --pairs 2 --baseline greedy --max-steps 10
      lfscan fly --sitl --gas examples/plume.toml --baseline lawnmower --max-steps 20

    A campaign's next sortie: `--continue RUN` with the same --world/--seed as RUN (the new run
    starts from RUN's measured voxels). Several pairs: `--sitl --pairs K` (2K vehicles, one map).
    """
    from lfscan_cli.flight.fly import fly as fly_run
    from lfscan_cli.flight.request import FlyRequest

    request = FlyRequest(
        sitl=sitl,
        sitl_binary=sitl_binary,
        leader_url=leader,
        follower_url=follower,
        leader_sysid=leader_sysid,
        follower_sysid=follower_sysid,
        policy=policy,
        baseline=baseline.value if baseline is not None else None,
        seed=seed,
        world_file=world,
        max_steps=max_steps,
        out=out,
        force=force,
        follower_mode=follower_mode.value if follower_mode is not None else None,
        response_delay_s=response_delay_s,
        config_file=config,
        signing_key_file=signing_key,
        gcs_out=gcs_out,
        no_gcs_failsafe_ok=no_gcs_failsafe_ok,
        gas_file=gas,
        continue_run=continue_run,
    )
    if gas is not None and pairs != 1:
        raise ConfigError("--gas flies one pair (the beams file is one pair's); leave out --pairs")
    if pairs != 1 and not sitl:
        raise ConfigError("--pairs needs --sitl (simulated vehicles); real vehicles fly one pair per command")
    # Everything is checked and loaded before a link opens or a vehicle arms.
    plan = request.resolve()
    if pairs != 1:
        return _fly_pairs(plan, pairs, json_out)
    if not sitl:
        confirm(plan.describe(), yes)
    steps = plan.config.max_steps
    on_event = _event_printer(steps, is_terminal() and not json_out)
    with safe_stop() as stop, progress("mission", steps + 1, "steps (+ landing)") as update:

        def prog(done: int, total: int, status: str) -> None:
            update(done, status=status)

        result = fly_run(plan, stop=stop, progress=prog, on_event=on_event)
        update(steps + 1, status="landed" if result.summary.get("landed") else "ended")
    summary = _with_lag(result.summary)
    _render(summary, json_out)
    if result.exit_code == 130:
        info("lfscan: interrupted; both vehicles were returned to launch")
        return 130
    if result.exit_code != 0:
        raise FlightError(
            f"{result.message} (both vehicles were sent to launch; landed: {result.summary.get('landed')})"
        )
    return 0


def _fly_pairs(plan: Any, pairs: int, json_out: bool) -> int:
    """`fly --sitl --pairs K`: the swarm flight of flight/swarm.py, rendered."""
    from lfscan_cli.flight.swarm import fly_swarm_sitl

    r = plan.request
    with _safe_stop() as stop:
        summary = fly_swarm_sitl(
            plan.inputs,
            plan.run_dir,
            pairs,
            seed=r.seed,
            sim_overrides=plan.sim_overrides,
            config=plan.config,
            safety=plan.safety,
            stop=stop,
            force=r.force,
            binary=str(r.sitl_binary) if r.sitl_binary is not None else None,
            on_event=_event_printer(plan.config.max_steps, terminal=False),  # warnings only
        )
    if json_out:
        print_json(summary)
    else:
        sep = summary.get("separation") or {}
        rows = [
            ("run folder", summary["run_dir"]),
            ("pairs", f"{pairs} ({2 * pairs} vehicles)"),
            ("coverage", f"{summary['coverage'] * 100:.1f} %"),
            ("steps (all pairs)", str(summary["steps"])),
            ("mission time", f"{summary['mission_s']:.1f} s"),
            (
                "min separation (tlog)",
                "-"
                if sep.get("min_m") is None
                else f"{sep['min_m']:.1f} m (limit {summary['separation_m']:g} m)",
            ),
            ("all landed", str(summary["landed"])),
        ]
        for pp in summary["per_pair"]:
            rows.append(
                (
                    f"pair {pp.get('pair')}",
                    f"{pp.get('end_reason')}: {pp.get('steps')} steps, landed {pp.get('landed')}",
                )
            )
        print_kv("lfscan fly --pairs", rows)
    code = int(summary.get("exit_code", 1))
    if code == 130:
        info("lfscan: interrupted; every vehicle was returned to launch")
        return 130
    if code != 0:
        raise FlightError(
            f"{summary.get('message')} (every vehicle was sent to launch; landed: {summary.get('landed')})"
        )
    return 0


def _with_lag(summary: dict[str, Any]) -> dict[str, Any]:
    """The flight's lag from the analysis layer (the same as `lfscan latency RUN`), stored in summary.json."""
    from lfscan_cli.analysis.run_lag import run_lag_summary
    from lfscan_cli.flight.report import record_lag

    run = summary.get("run_dir")
    if not run or not summary.get("steps"):
        lag: dict[str, Any] = {"latency_s": None, "why": "no mission steps flown"}
    else:
        lag = run_lag_summary(
            Path(run),
            leader_sysid=(summary.get("leader") or {}).get("sysid"),
            follower_sysid=(summary.get("follower") or {}).get("sysid"),
        )
    try:
        return {**record_lag(Path(run), lag), "run_dir": run} if run else summary
    except OSError:
        return {**summary, "follower_lag_s": lag.get("latency_s"), "lag": lag}


def _pair_sysids(pair: int | None, leader_sysid: int | None, follower_sysid: int | None) -> tuple:
    """--pair P as system ids (2P-1, 2P); refused next to explicit ones that differ."""
    if pair is None:
        return leader_sysid, follower_sysid
    from lfscan_cli.flight.swarm import MAX_PAIRS, pair_sysids

    if not 1 <= pair <= MAX_PAIRS:
        raise ConfigError(f"--pair must be in 1..{MAX_PAIRS}, got {pair}")
    lid, fid = pair_sysids(pair)
    for name, given, want in (
        ("--leader-sysid", leader_sysid, lid),
        ("--follower-sysid", follower_sysid, fid),
    ):
        if given is not None and given != want:
            raise ConfigError(f"{name} {given} contradicts --pair {pair} (system {want})")
    return lid, fid


def register(app: typer.Typer) -> None:
    from lfscan_cli.cli import vehicle_cmd

    app.command("fly")(fly)
    vehicle_cmd.register(app)
