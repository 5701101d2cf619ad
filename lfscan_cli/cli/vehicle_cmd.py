"""`lfscan orbit`, `lfscan rtl`, `lfscan signing setup`: one-off operations on the pair's vehicles."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, confirm, info, print_json, print_kv
from lfscan_cli.cli.fly_cmd import DebugOpt, ForceOpt, SigningKeyOpt, _pair_sysids, safe_stop
from lfscan_cli.cli.signals import sigterm_as_interrupt
from lfscan_cli.errors import ConfigError, FlightError
from lfscan_cli.mavlink_signing import resolve_key


def orbit(
    cw: Annotated[bool, typer.Option("--cw/--ccw", help="Clockwise or counter-clockwise (seen from above).")],
    leader: Annotated[str, typer.Option("--leader", help="Leader connection URL.")],
    follower: Annotated[str, typer.Option("--follower", help="Follower connection URL.")],
    steps: Annotated[int, typer.Option("--steps", help="Number of 45-degree steps.")] = 1,
    world: Annotated[
        Path | None, typer.Option("--world", help="World .npz: check the arc's clearance on it.")
    ] = None,
    leader_sysid: Annotated[
        int | None, typer.Option(help="Leader system id (default: the one autopilot heard).")
    ] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id.")] = None,
    pair: Annotated[
        int | None,
        typer.Option("--pair", help="Pair P of a several-pair flight: leader system id 2P-1, follower 2P."),
    ] = None,
    signing_key: SigningKeyOpt = None,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation.")] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for the tlog and events (default runs/orbit-...).")
    ] = None,
    force: ForceOpt = False,
    json_out: JsonOpt = False,
    debug: DebugOpt = False,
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
    from lfscan_cli.flight.run_folder import check_out_folder
    from lfscan_cli.world import load_world

    if not 1 <= steps <= 8:
        raise ConfigError(f"--steps must be 1..8 (x 45 degrees), got {steps}")
    check_urls(leader, follower)
    if out is not None:
        check_out_folder(out, force=force)
    leader_sysid, follower_sysid = _pair_sysids(pair, leader_sysid, follower_sysid)
    w = load_world(world) if world is not None else None
    key = resolve_key(signing_key)
    confirm(
        f"Fly the follower at {follower} {steps} x 45 degrees {'clockwise' if cw else 'counter-clockwise'} around the leader?",
        yes,
    )
    run_dir = out if out is not None else Path("runs") / time.strftime("orbit-%Y%m%d-%H%M%S")
    with safe_stop() as stop:
        try:
            res = orbit_run(
                leader, follower, direction=1 if cw else -1, steps=steps, run_dir=run_dir, world=w,
                leader_sysid=leader_sysid, follower_sysid=follower_sysid, stop=stop, force=force,
                signing_key=key,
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
    leader_sysid: Annotated[
        int | None, typer.Option(help="Leader system id (default: the one autopilot heard).")
    ] = None,
    follower_sysid: Annotated[int | None, typer.Option(help="Follower system id.")] = None,
    pair: Annotated[
        int | None,
        typer.Option("--pair", help="Pair P of a several-pair flight: leader system id 2P-1, follower 2P."),
    ] = None,
    signing_key: SigningKeyOpt = None,
    wait_landed_s: Annotated[
        float, typer.Option("--wait-landed-s", help="Also wait this long for both to land and disarm.")
    ] = 0.0,
    connect_timeout_s: Annotated[
        float, typer.Option("--connect-timeout-s", help="Time allowed to hear each vehicle, s.")
    ] = 15.0,
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for the tlog and events (default runs/rtl-...).")
    ] = None,
    force: ForceOpt = False,
    yes: Annotated[
        bool,
        typer.Option(
            "--yes",
            "-y",
            help="Do not ask for confirmation (rtl never asks: returning both home is always the safe side).",
        ),
    ] = False,
    json_out: JsonOpt = False,
    debug: DebugOpt = False,
) -> int:
    """Return both vehicles to launch; exit 0 only when both report RTL (and, with --wait-landed-s, landed).

    Each vehicle is asked for its position and landed state, switched to RTL (ArduCopter mode 6) and
    confirmed by the mode its heartbeat reports; a vehicle that cannot be reached, refuses, or does
    not land in time is named with what did not happen, and the exit code is 1.

    \b
    Examples:
      lfscan rtl --leader udpin://0.0.0.0:14540 --follower udpin://0.0.0.0:14541
      lfscan rtl --leader tcpout://127.0.0.1:5760 --follower tcpout://127.0.0.1:5770 --wait-landed-s 120 --json
      lfscan rtl --pair 2 --leader udpin://0.0.0.0:14542 --follower udpin://0.0.0.0:14543
    """
    from lfscan_cli.flight.commands import rtl as rtl_run
    from lfscan_cli.flight.relay import check_urls
    from lfscan_cli.flight.run_folder import check_out_folder

    check_urls(leader, follower)
    if out is not None:
        check_out_folder(out, force=force)
    leader_sysid, follower_sysid = _pair_sysids(pair, leader_sysid, follower_sysid)
    run_dir = out if out is not None else Path("runs") / time.strftime("rtl-%Y%m%d-%H%M%S")
    key = resolve_key(signing_key)
    with sigterm_as_interrupt():
        res = rtl_run(
            leader,
            follower,
            run_dir=run_dir,
            leader_sysid=leader_sysid,
            follower_sysid=follower_sysid,
            wait_landed_s=wait_landed_s,
            connect_timeout_s=connect_timeout_s,
            force=force,
            signing_key=key,
        )
    if json_out:
        print_json(res)
    else:
        rows = []
        for role in ("leader", "follower"):
            r = res[role]
            text = f"mode {r['mode']}, RTL {'confirmed' if r['rtl_confirmed'] else 'NOT confirmed'}"
            if wait_landed_s > 0:
                text += ", landed and disarmed" if r["landed"] else ", NOT landed"
            why = r["error"] or r["landing_error"]
            rows.append((f"{role} (sys {r['sysid']})", text + (f" - {why}" if why else "")))
        print_kv("lfscan rtl", rows)
    if not res["ok"]:
        no_rtl = [r for r in ("leader", "follower") if not res[r]["rtl_confirmed"] or res[r]["error"]]
        if no_rtl:
            raise FlightError(
                f"RTL not confirmed for the {' and the '.join(no_rtl)}: {res[no_rtl[0]]['error'] or 'mode not reported'}"
            )
        not_down = [r for r in ("leader", "follower") if res[r]["landing_error"]]
        raise FlightError(f"the {' and the '.join(not_down)}: {res[not_down[0]]['landing_error']}")
    return 0


signing_app = typer.Typer(help="MAVLink 2 message signing: put a key on the vehicles.", no_args_is_help=True)


@signing_app.command("setup")
def signing_setup(
    urls: Annotated[
        list[str], typer.Argument(help="Vehicle connection URLs (one or more), e.g. tcpout://127.0.0.1:5760.")
    ],
    signing_key: Annotated[
        Path | None,
        typer.Option(
            "--signing-key",
            help="Key file (64 hex digits, or passphrase:TEXT as MAVProxy's signing setup); default $LFSCAN_SIGNING_KEY.",
        ),
    ] = None,
    sysid: Annotated[
        int | None,
        typer.Option("--sysid", help="Only the autopilot with this system id (default: the first heard)."),
    ] = None,
    timeout_s: Annotated[float, typer.Option("--timeout-s", help="Time allowed per vehicle, s.")] = 15.0,
    json_out: JsonOpt = False,
    debug: DebugOpt = False,
) -> int:
    """Send SETUP_SIGNING with the key to each vehicle and check that it then signs with it.

    After this, fly, orbit and rtl with the same --signing-key (or $LFSCAN_SIGNING_KEY) sign every
    frame they send and ignore (and count) unsigned or badly signed frames from the vehicles. Vehicles
    must be disarmed. The same key as MAVProxy's `signing setup PASSPHRASE` is `passphrase:PASSPHRASE`.

    \b
    Examples:
      lfscan signing setup tcpout://127.0.0.1:5760 tcpout://127.0.0.1:5770 --signing-key pair.key
      LFSCAN_SIGNING_KEY=passphrase:secret lfscan signing setup udpin://0.0.0.0:14540
    """
    from lfscan_cli.flight.signing import setup_signing

    key = resolve_key(signing_key)
    if key is None:
        raise ConfigError("no signing key: pass --signing-key FILE or set LFSCAN_SIGNING_KEY")
    if not (timeout_s > 0):
        raise ConfigError(f"--timeout-s must be > 0, got {timeout_s}")
    done = [setup_signing(u, key, sysid=sysid, timeout_s=timeout_s).to_dict() for u in urls]
    if json_out:
        print_json({"vehicles": done})
    else:
        print_kv(
            "lfscan signing setup",
            [
                (d["url"], f"system {d['sysid']}: signing with the key (signed heartbeat received)")
                for d in done
            ],
        )
    return 0


def register(app: typer.Typer) -> None:
    app.command("orbit")(orbit)
    app.command("rtl")(rtl)
    app.add_typer(signing_app, name="signing")
