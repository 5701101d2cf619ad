"""`lfscan fly`, `lfscan orbit`, `lfscan rtl`: fly the pair, rotate the follower, bring both home."""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from lfscan_cli.cli.common import JsonOpt, confirm, info, is_terminal, print_json, print_kv, progress
from lfscan_cli.errors import ConfigError, FlightError, PolicyError

BASELINES = ("random", "lawnmower", "greedy")


def default_policy_dir() -> Path:
    """The shipped policy: `policies/default` next to the source tree (a checkout or editable install),
    else under the current folder."""
    import lfscan_cli

    here = Path(lfscan_cli.__file__).resolve().parent.parent / "policies" / "default"
    if here.exists():
        return here
    return Path("policies") / "default"


@contextmanager
def _safe_stop() -> Iterator[threading.Event]:
    """Ctrl-C sets the event (the flight returns both vehicles, then exits 130) instead of killing it."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: Any) -> None:
        if not stop.is_set():
            info("lfscan: stopping - both vehicles return to launch and land (this takes a moment)")
        else:
            info("lfscan: already returning to launch; waiting for both vehicles to land")
        stop.set()

    # SIGTERM (kill, a process manager, a closing session) gets the same safe return as Ctrl-C.
    old = signal.signal(signal.SIGINT, handler)
    old_term = signal.signal(signal.SIGTERM, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, old)
        signal.signal(signal.SIGTERM, old_term)


@contextmanager
def _term_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt (exit 130 with logs closed) instead of killing the process."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _load_toml_tables(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    from lfscan_cli.config import load_toml

    doc = load_toml(path)
    known = {"flight", "safety", "sim", "env", "world"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise ConfigError(
            f"unknown table(s) in {path}: {', '.join(unknown)} (known: {', '.join(sorted(known))})"
        )
    return doc


def _policy_and_env(
    policy: Path | None, baseline: str | None, doc: dict[str, Any], seed: int
) -> tuple[Any, Any, dict]:
    from lfscan_cli.env.config import EnvConfig, env_config_from_toml

    if baseline is not None:
        if policy is not None:
            raise ConfigError("give --policy or --baseline, not both")
        if baseline not in BASELINES:
            raise ConfigError(f"unknown baseline {baseline!r} (choose from {', '.join(BASELINES)})")
        from lfscan_cli.rl.policy import make_baseline

        env_cfg = env_config_from_toml(doc) if ("env" in doc or "world" in doc) else EnvConfig()
        return make_baseline(baseline, env_cfg, seed), env_cfg, {"policy": f"baseline:{baseline}"}
    from lfscan_cli.rl.policy import load_policy

    path = policy if policy is not None else default_policy_dir()
    if not path.exists():
        raise PolicyError(
            f"no policy at {path}"
            + (" (the shipped default)" if policy is None else "")
            + f"; pass --policy DIR or --baseline NAME ({', '.join(BASELINES)})"
        )
    try:
        pol = load_policy(path)
    except PolicyError as e:
        if policy is not None:
            raise
        raise PolicyError(
            f"the shipped policy cannot be used ({e}); pass --policy DIR or --baseline NAME"
        ) from None
    conflicts = _env_conflicts(doc, pol.env_config)
    if conflicts:
        raise ConfigError(
            f"the policy at {path} flies with the environment it was trained with, but the --config file "
            f"sets {'; '.join(conflicts[:3])}{' ...' if len(conflicts) > 3 else ''}: remove these from "
            "[env]/[world] (use --world FILE for another map)"
        )
    return pol, pol.env_config, {"policy": str(path)}


def _env_conflicts(doc: dict[str, Any], env_cfg: Any) -> list[str]:
    """Keys the file's [env]/[world] tables set to values other than the policy's (unknown keys raise)."""
    if "env" not in doc and "world" not in doc:
        return []
    from lfscan_cli.config import to_dict
    from lfscan_cli.env.config import env_config_from_toml

    env_config_from_toml(doc)  # unknown keys and bad values are errors, as without a policy
    table = dict(doc.get("env") or {})
    if "world" in doc:
        table["world"] = doc["world"]
    have = to_dict(env_cfg)
    out: list[str] = []

    def walk(given: dict[str, Any], actual: dict[str, Any], prefix: str) -> None:
        for k, v in given.items():
            a = actual.get(k)
            if isinstance(v, dict) and isinstance(a, dict):
                walk(v, a, f"{prefix}{k}.")
                continue
            same = a == v or (isinstance(a, list) and isinstance(v, list | tuple) and list(v) == a)
            if isinstance(a, int | float) and isinstance(v, int | float) and not isinstance(v, bool):
                same = float(a) == float(v)
            if not same:
                out.append(f"{prefix}{k} = {v!r} (policy: {a!r})")

    walk(table, have, "env.")
    return out


def _world(world_file: Path | None, env_cfg: Any, seed: int) -> tuple[Any, dict]:
    from lfscan_cli.world import generate_world, load_world

    if world_file is not None:
        w = load_world(world_file)
        return w, {"world": str(world_file), "world_digest": w.digest()}
    w = generate_world(env_cfg.world, seed)
    return w, {"world": f"generated seed {seed}", "world_seed": seed, "world_digest": w.digest()}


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
    print_kv("lfscan fly", pairs)
    info(
        f"run folder: {summary.get('run_dir')}  (next: lfscan latency {summary.get('run_dir')}; lfscan plot {summary.get('run_dir')})"
    )


def _check_binary(path: Path) -> None:
    if not path.is_file():
        raise ConfigError(f"--sitl-binary {path}: no such file")
    if not os.access(path, os.X_OK):
        raise ConfigError(f"--sitl-binary {path}: not executable (chmod +x it)")


def _check_out(out: Path | None) -> None:
    if out is None:
        return
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    if (out / "flight.tlog").exists():
        raise ConfigError(f"--out {out} already holds a flight (flight.tlog); choose another folder")


def _check_sim_table(table: dict[str, Any] | None, response_delay_s: float | None) -> None:
    """The [sim] table's keys and values, checked like the simulator will (unknown keys are errors)."""
    from lfscan_cli.config import from_dict
    from lfscan_cli.flight.fly import SITL_SIM_DEFAULTS
    from lfscan_cli.sim.config import SimConfig

    fields = {**SITL_SIM_DEFAULTS, **(table or {})}
    if response_delay_s is not None:
        fields["response_delay_s"] = response_delay_s
    from_dict(SimConfig, fields, where="sim").validate()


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
}


def _event_line(ev: dict, max_steps: int, terminal: bool) -> str | None:
    """One readable line for an event, or None when it is not shown (pipes get warnings only)."""
    kind = str(ev.get("kind"))
    if kind in _WARN_EVENTS:
        return _WARN_EVENTS[kind](ev)
    if not terminal:
        return None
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
        typer.Option(help="Leader MAVLink system id (default: whatever the URL's vehicle reports)."),
    ] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower MAVLink system id.")] = None,
    yes: Annotated[
        bool, typer.Option("--yes", "-y", help="Do not ask for confirmation before flying real vehicles.")
    ] = False,
    policy: Annotated[
        Path | None, typer.Option("--policy", help="Policy folder (default: the shipped policies/default).")
    ] = None,
    baseline: Annotated[
        str | None,
        typer.Option("--baseline", help=f"Fly a rule-based policy instead: {', '.join(BASELINES)}."),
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
        Path | None, typer.Option("--out", help="Run folder (default runs/fly-YYYYmmdd-HHMMSS).")
    ] = None,
    follower_mode: Annotated[
        str | None,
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
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML with [flight], [safety], [sim], [env], [world] tables; unknown keys are errors. "
            "A policy flies with the env it was trained with: [env]/[world] values that differ from it "
            "are refused (they apply with --baseline).",
        ),
    ] = None,
    json_out: JsonOpt = False,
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
      lfscan fly --sitl --sitl-binary ~/ardupilot/build/sitl/bin/arducopter
      lfscan fly --leader udpin://0.0.0.0:14550 --follower udpin://0.0.0.0:14560 --world site.npz
    """
    from lfscan_cli.config import from_dict, replace
    from lfscan_cli.flight.fly import FlightInputs, default_run_dir, fly_sitl
    from lfscan_cli.flight.fly import fly as fly_run
    from lfscan_cli.flight.mission import FlightConfig
    from lfscan_cli.flight.safety import SafetyConfig

    if sitl and (leader or follower):
        raise ConfigError("--sitl starts its own vehicles: leave out --leader/--follower")
    if not sitl and (leader is None or follower is None):
        raise ConfigError("give --sitl, or both --leader URL and --follower URL")
    if sitl_binary is not None and not sitl:
        raise ConfigError("--sitl-binary goes with --sitl")
    if response_delay_s is not None and (not sitl or sitl_binary is not None):
        raise ConfigError("--response-delay-s applies to the embedded simulator (--sitl) only")
    # Everything is checked before a link opens or a vehicle arms.
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"--max-steps must be >= 1, got {max_steps}")
    if response_delay_s is not None and not (math.isfinite(response_delay_s) and response_delay_s >= 0):
        raise ConfigError(f"--response-delay-s must be a finite number >= 0, got {response_delay_s}")
    for opt, sid in (("--leader-sysid", leader_sysid), ("--follower-sysid", follower_sysid)):
        if sid is not None and not 1 <= sid <= 255:
            raise ConfigError(f"{opt} must be a MAVLink system id 1..255, got {sid}")
    if leader_sysid is not None and leader_sysid == follower_sysid:
        raise ConfigError("--leader-sysid and --follower-sysid must differ")
    if not sitl:
        from lfscan_cli.flight.relay import check_urls

        check_urls(str(leader), str(follower))
    if sitl_binary is not None:
        _check_binary(sitl_binary)
    _check_out(out)
    doc = _load_toml_tables(config)
    fcfg = from_dict(FlightConfig, doc.get("flight"), where="flight")
    fcfg = replace(
        fcfg, {"max_steps": max_steps, "follower_mode": follower_mode, "seed": seed}, where="flight"
    )
    fcfg.validate()
    scfg = from_dict(SafetyConfig, doc.get("safety"), where="safety")
    if sitl and sitl_binary is None:
        _check_sim_table(doc.get("sim"), response_delay_s)
    pol, env_cfg, pinfo = _policy_and_env(policy, baseline, doc, seed)
    w, winfo = _world(world, env_cfg, seed)
    run_dir = out if out is not None else default_run_dir()
    inputs = FlightInputs(w, env_cfg, pol, {**pinfo, **winfo})
    if not sitl:
        confirm(
            f"Fly the pair at {leader} (leader) and {follower} (follower)? Both will arm, take off and follow "
            f"{pinfo['policy']} for up to {fcfg.max_steps} steps",
            yes,
        )

    on_event = _event_printer(fcfg.max_steps, is_terminal() and not json_out)

    with _safe_stop() as stop, progress("flying", fcfg.max_steps, "steps") as update:

        def prog(done: int, total: int, status: str) -> None:
            update(done, status=status)

        if sitl:
            sim_over = dict(doc.get("sim") or {})
            if response_delay_s is not None:
                sim_over["response_delay_s"] = response_delay_s
            result = fly_sitl(
                inputs,
                run_dir,
                seed=seed,
                sim_overrides=sim_over,
                binary=str(sitl_binary) if sitl_binary is not None else None,
                config=fcfg,
                safety=scfg,
                stop=stop,
                progress=prog,
                on_event=on_event,
            )
        else:
            result = fly_run(
                inputs,
                run_dir,
                leader_url=str(leader),
                follower_url=str(follower),
                leader_sysid=leader_sysid,
                follower_sysid=follower_sysid,
                config=fcfg,
                safety=scfg,
                stop=stop,
                progress=prog,
                on_event=on_event,
            )
    _render(result.summary, json_out)
    if result.exit_code == 130:
        info("lfscan: interrupted; both vehicles were returned to launch")
        return 130
    if result.exit_code != 0:
        raise FlightError(
            f"{result.message} (both vehicles were sent to launch; landed: {result.summary.get('landed')})"
        )
    return 0


def orbit(
    cw: Annotated[bool, typer.Option("--cw/--ccw", help="Clockwise or counter-clockwise (seen from above).")],
    leader: Annotated[str, typer.Option("--leader", help="Leader connection URL.")],
    follower: Annotated[str, typer.Option("--follower", help="Follower connection URL.")],
    steps: Annotated[int, typer.Option("--steps", help="Number of 45-degree steps.")] = 1,
    world: Annotated[
        Path | None, typer.Option("--world", help="World .npz: check the arc's clearance on it.")
    ] = None,
    leader_sysid: Annotated[int | None, typer.Option(help="Leader system id.")] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id.")] = None,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation.")] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for the tlog and events (default runs/orbit-...).")
    ] = None,
    json_out: JsonOpt = False,
) -> int:
    """Rotate the follower around the hovering leader by N x 45 degrees along the arc.

    Both vehicles must be airborne in GUIDED. The follower keeps its distance and altitude; with
    --world every arc target and path is checked for clearance (otherwise only against a box around
    the pair). Ctrl-C stops the follower where it is (BRAKE) and exits 130.

    \b
    Examples:
      lfscan orbit --cw --leader udpin://0.0.0.0:14540 --follower udpin://0.0.0.0:14541 --yes
      lfscan orbit --ccw --steps 2 --leader tcpout://127.0.0.1:5760 --follower tcpout://127.0.0.1:5770 --world site.npz
    """
    from lfscan_cli.flight.commands import orbit as orbit_run
    from lfscan_cli.flight.relay import check_urls
    from lfscan_cli.world import load_world

    if not 1 <= steps <= 8:
        raise ConfigError(f"--steps must be 1..8 (x 45 degrees), got {steps}")
    check_urls(leader, follower)
    _check_out(out)
    w = load_world(world) if world is not None else None
    confirm(
        f"Fly the follower at {follower} {steps} x 45 degrees {'clockwise' if cw else 'counter-clockwise'} around the leader?",
        yes,
    )
    run_dir = out if out is not None else Path("runs") / time.strftime("orbit-%Y%m%d-%H%M%S")
    with _safe_stop() as stop:
        try:
            res = orbit_run(
                leader, follower, direction=1 if cw else -1, steps=steps, run_dir=run_dir, world=w,
                leader_sysid=leader_sysid, follower_sysid=follower_sysid, stop=stop,
            )  # fmt: skip
        except KeyboardInterrupt:
            info("lfscan: interrupted; the follower was told to hold (BRAKE)")
            return 130
    if json_out:
        print_json(res)
    else:
        print_kv(
            "lfscan orbit",
            [
                ("direction", res["direction"]),
                ("steps", res["steps"]),
                ("radius", f"{res['radius_m']:.1f} m"),
                ("bearing", f"{res['bearing_from_deg']:.0f} -> {res['bearing_to_deg']:.0f} deg"),
                ("clearance checked on world", res["world_checked"]),
                ("run folder", res["run_dir"]),
            ],
        )
    return 0


def rtl(
    leader: Annotated[str, typer.Option("--leader", help="Leader connection URL.")],
    follower: Annotated[str, typer.Option("--follower", help="Follower connection URL.")],
    leader_sysid: Annotated[int | None, typer.Option(help="Leader system id.")] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id.")] = None,
    wait_landed_s: Annotated[
        float, typer.Option("--wait-landed-s", help="Also wait this long for both to land and disarm.")
    ] = 0.0,
    connect_timeout_s: Annotated[
        float, typer.Option("--connect-timeout-s", help="Time allowed to hear each vehicle, s.")
    ] = 15.0,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for the tlog and events (default runs/rtl-...).")
    ] = None,
    json_out: JsonOpt = False,
) -> int:
    """Return both vehicles to launch; exit 0 only when both report RTL.

    Each vehicle is switched to RTL (ArduCopter mode 6) and confirmed by the mode its heartbeat
    reports; a vehicle that cannot be reached or refuses is named and the exit code is 1.

    \b
    Examples:
      lfscan rtl --leader udpin://0.0.0.0:14540 --follower udpin://0.0.0.0:14541
      lfscan rtl --leader tcpout://127.0.0.1:5760 --follower tcpout://127.0.0.1:5770 --wait-landed-s 120 --json
    """
    from lfscan_cli.flight.commands import rtl as rtl_run

    _check_out(out)
    run_dir = out if out is not None else Path("runs") / time.strftime("rtl-%Y%m%d-%H%M%S")
    with _term_as_interrupt():
        res = rtl_run(
            leader,
            follower,
            run_dir=run_dir,
            leader_sysid=leader_sysid,
            follower_sysid=follower_sysid,
            wait_landed_s=wait_landed_s,
            connect_timeout_s=connect_timeout_s,
        )
    if json_out:
        print_json(res)
    else:
        rows = []
        for role in ("leader", "follower"):
            r = res[role]
            rows.append((f"{role} (sys {r['sysid']})", f"mode {r['mode']}, RTL {'confirmed' if r['rtl_confirmed'] else 'NOT confirmed'}"
                         + (f", landed {r['landed']}" if wait_landed_s > 0 else "") + (f" - {r['error']}" if r["error"] else "")))  # fmt: skip
        print_kv("lfscan rtl", rows)
    if not res["ok"]:
        bad = [r for r in ("leader", "follower") if not res[r]["rtl_confirmed"] or res[r]["error"]]
        raise FlightError(
            f"RTL not confirmed for the {' and the '.join(bad)}: {res[bad[0]]['error'] or 'mode not reported'}"
        )
    return 0


def register(app: typer.Typer) -> None:
    app.command("fly")(fly)
    app.command("orbit")(orbit)
    app.command("rtl")(rtl)
