"""`lfscan sim`: run simulated ArduCopters that speak MAVLink 2 until Ctrl-C (or --duration-s)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Annotated

import typer

from lfscan_cli.cli.common import JsonOpt, info, print_json, print_table
from lfscan_cli.cli.signals import sigterm_as_interrupt
from lfscan_cli.errors import ConfigError


def sim(
    vehicles: Annotated[
        int, typer.Option("--vehicles", "-n", help="Number of copters (system ids 1..N).")
    ] = 2,
    tcp: Annotated[
        bool, typer.Option("--tcp", help="TCP servers on 5760 + 10(k-1) like ArduPilot SITL instead of UDP.")
    ] = False,
    port_base: Annotated[
        int | None, typer.Option(help="Port of vehicle 1 (UDP default 14540, TCP default 5760).")
    ] = None,
    host: Annotated[
        str | None,
        typer.Option(
            help="UDP: address the vehicles send to; TCP: address to listen on (default 127.0.0.1)."
        ),
    ] = None,
    world: Annotated[Path | None, typer.Option("--world", help="World .npz (terrain and obstacles).")] = None,
    seed: Annotated[
        int | None,
        typer.Option("--seed", help="Generate a world from this seed (also seeds noise and gusts)."),
    ] = None,
    home: Annotated[
        str | None,
        typer.Option(help="Reference home LAT,LON,ALT (deg, deg, m AMSL); default CMAC or world centre."),
    ] = None,
    offset_m: Annotated[
        list[str] | None,
        typer.Option(
            "--offset-m", help="Home offset N,E in metres of vehicle 1, 2, ... (repeat per vehicle)."
        ),
    ] = None,
    response_delay_s: Annotated[
        float, typer.Option(help="Delay before motion commands take effect, seconds (follower lag studies).")
    ] = 0.0,
    speed_m_s: Annotated[float | None, typer.Option(help="Horizontal speed limit WPNAV_SPEED, m/s.")] = None,
    gps_warmup_s: Annotated[float, typer.Option(help="Seconds until GPS/EKF are ready to arm.")] = 5.0,
    wind_gust_m_s: Annotated[float, typer.Option(help="Std of the wind gust velocity, m/s.")] = 0.2,
    loss_pct: Annotated[
        str | None, typer.Option(help="Packet loss percent each way: one value or one per vehicle (0,20).")
    ] = None,
    latency_s: Annotated[
        str | None, typer.Option(help="Extra one-way link latency, s: one value or one per vehicle.")
    ] = None,
    jitter_s: Annotated[
        str | None, typer.Option(help="Random extra latency 0..J s: one value or per vehicle.")
    ] = None,
    outage: Annotated[
        list[str] | None, typer.Option(help="Link outage SYSID:START_S:DURATION_S (repeatable).")
    ] = None,
    battery_failure: Annotated[
        list[str] | None, typer.Option(help="Battery failure SYSID:AT_S:FRACTION_LEFT (repeatable).")
    ] = None,
    gps_loss: Annotated[
        list[str] | None, typer.Option(help="GPS loss SYSID:AT_S[:DURATION_S] (repeatable).")
    ] = None,
    fs_gcs_enable: Annotated[
        int,
        typer.Option(
            help="GCS failsafe as ArduCopter's FS_GCS_ENABLE: 0 off, 1 RTL, 5 LAND, 7 BRAKE (others RTL) "
            "after --fs-gcs-timeout-s without heartbeats from system 255 while armed."
        ),
    ] = 0,
    fs_gcs_timeout_s: Annotated[float, typer.Option(help="FS_GCS_TIMEOUT, seconds (2..120).")] = 5.0,
    signing_key: Annotated[
        Path | None,
        typer.Option(
            help="MAVLink 2 signing key file (64 hex digits or 'passphrase:TEXT'; default: the "
            "LFSCAN_SIGNING_KEY variable): unsigned or badly signed commands get no effect."
        ),
    ] = None,
    unasked_telemetry: Annotated[
        bool,
        typer.Option(
            "--unasked-telemetry/--no-unasked-telemetry",
            help="Stream position, attitude, status... from the start. ArduPilot does not: by default "
            "only HEARTBEAT until a client asks (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM).",
        ),
    ] = False,
    logs: Annotated[
        Path, typer.Option("--logs", help="Folder for DataFlash .BIN and truth .jsonl logs.")
    ] = Path("logs"),
    no_logs: Annotated[bool, typer.Option("--no-logs", help="Write no logs.")] = False,
    duration_s: Annotated[
        float | None,
        typer.Option(help="Stop after this many seconds (exit 0) instead of waiting for Ctrl-C."),
    ] = None,
    json_out: JsonOpt = False,
) -> None:
    """Start simulated ArduCopters (MAVLink 2, GUIDED/RTL/LAND, telemetry, params, faults, logs).

    Vehicle k has system id k. UDP (default): vehicle k sends to 127.0.0.1:14540+k-1 and answers
    whoever talks to it, so a client listens with udpin://0.0.0.0:14540. --tcp: vehicle k is a TCP
    server on 5760+10(k-1), like ArduPilot SITL. Runs until Ctrl-C (exit 130) or --duration-s.

    \b
    Examples:
      lfscan sim --vehicles 2
      lfscan sim --tcp --seed 3 --response-delay-s 1.0
      lfscan sim --loss-pct 0,20 --outage 2:30:5 --duration-s 120 --json
      lfscan sim --fs-gcs-enable 1 --fs-gcs-timeout-s 5
      mavproxy.py --master udpin:0.0.0.0:14540     # in another terminal
    """
    from lfscan_cli.mavlink_signing import resolve_key
    from lfscan_cli.sim.options import SimOptions

    if duration_s is not None and not duration_s > 0:
        raise ConfigError(f"--duration-s must be > 0, got {duration_s}")
    cfg = SimOptions(
        vehicles=vehicles,
        tcp=tcp,
        port_base=port_base,
        host=host,
        world=world,
        seed=seed,
        home=home,
        offset_m=offset_m or [],
        response_delay_s=response_delay_s,
        speed_m_s=speed_m_s,
        gps_warmup_s=gps_warmup_s,
        wind_gust_m_s=wind_gust_m_s,
        loss_pct=loss_pct,
        latency_s=latency_s,
        jitter_s=jitter_s,
        outage=outage or [],
        battery_failure=battery_failure or [],
        gps_loss=gps_loss or [],
        fs_gcs_enable=fs_gcs_enable,
        fs_gcs_timeout_s=fs_gcs_timeout_s,
        signing_key=resolve_key(signing_key),
        stream_unasked=unasked_telemetry,
        logs=None if no_logs else logs,
    ).to_config()
    stop = threading.Event()
    # SIGTERM (a process manager, `kill`) stops as cleanly as Ctrl-C: logs closed, exit 130.
    with sigterm_as_interrupt():
        _run(cfg, stop, vehicles, duration_s, json_out)


def _run(cfg, stop: threading.Event, vehicles: int, duration_s: float | None, json_out: bool) -> None:
    from lfscan_cli.sim import Simulator

    # Warnings from the simulator thread (it falls behind real time) are shown as they happen.
    with Simulator(cfg, on_event=lambda e: info(f"lfscan sim: {e['message']}")) as s:
        urls = s.connection_urls()
        rows = []
        for k in range(1, vehicles + 1):
            lat, lon, alt = s.home_lla(k)
            paths = s.log_paths(k)
            rows.append(
                {
                    "sysid": k,
                    "url": urls[k - 1],
                    "home_lat_deg": round(lat, 7),
                    "home_lon_deg": round(lon, 7),
                    "home_alt_m": round(alt, 2),
                    "log_bin": str(paths[0]) if paths else None,
                    "log_truth": str(paths[1]) if paths else None,
                }
            )
        if json_out:
            print_json(
                {
                    "transport": cfg.transport,
                    "vehicles": rows,
                    "duration_s": duration_s,
                    "signing": cfg.signing_key is not None,
                    "fs_gcs_enable": cfg.fs_gcs_enable,
                }
            )
        else:
            print_table(
                "lfscan sim: simulated ArduCopters",
                ["sysid", "connect with (MAVSDK URL)", "home lat", "home lon", "home alt m", "log"],
                [
                    (
                        r["sysid"],
                        r["url"],
                        f"{r['home_lat_deg']:.7f}",
                        f"{r['home_lon_deg']:.7f}",
                        f"{r['home_alt_m']:.2f}",
                        Path(str(r["log_bin"])).name if r["log_bin"] else "-",
                    )
                    for r in rows
                ],
            )
        if s.log_dir is not None and not json_out:
            info(f"logs in {s.log_dir}/")
        if cfg.signing_key is not None:
            info("MAVLink 2 signing on: unsigned or badly signed commands are ignored")
        info("running" + (f" for {duration_s:g} s" if duration_s else "; Ctrl-C to stop"))
        # Wait in short slices so Ctrl-C is handled promptly; stop early if the simulator thread dies.
        end = None if duration_s is None else time.monotonic() + duration_s
        while end is None or time.monotonic() < end:
            stop.wait(0.5 if end is None else max(0.0, min(0.5, end - time.monotonic())))
            s.check_alive()
        for k in range(1, vehicles + 1):
            st = s.link_stats(k)
            refused = ""
            if cfg.signing_key is not None:
                refused = f", ignored {st.rejected_unsigned} unsigned / {st.rejected_signature} badly signed"
            info(
                f"vehicle {k}: sent {st.sent} packets, received {st.received}, "
                f"dropped {st.dropped_out} out / {st.dropped_in} in{refused}"
            )


def register(app: typer.Typer) -> None:
    app.command("sim")(sim)
