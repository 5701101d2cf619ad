"""Pre-flight checks on connected vehicles, before anything arms: each a function of the links.

- `wait_ready`: GPS fix, EKF (position, home, AHRS health) and the vehicle's own pre-arm checks, as
  its telemetry says; an event (`waiting`) whenever what a vehicle waits for changes.
- `check_param_names`: the parameters lfscan wrote into a SITL's defaults file must be ones the
  firmware has (ArduPilot skips unknown names in a defaults file silently).
- `check_gcs_failsafe`: FS_GCS_ENABLE, the vehicle's own way home if lfscan dies: required on real
  vehicles (or overridden, loudly), switched on for simulated ones.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from lfscan_cli.errors import FlightError, SafetyError
from lfscan_cli.flight.link import VehicleLink, WaitCancelled

GCS_FAILSAFE_POLICIES = ("require", "set", "override")
"""require: refuse a vehicle whose FS_GCS_ENABLE is 0; set: switch it on (simulators); override: fly anyway."""


def wait_ready(
    links: dict[str, VehicleLink],
    events: Any,
    timeout_s: float,
    *,
    stop: threading.Event | None = None,
    on_wait: Callable[[str, str], None] | None = None,
) -> None:
    """Wait until every vehicle has GPS, EKF, home and passes its pre-arm checks (as far as its
    telemetry says), logging a `waiting` event whenever what a vehicle waits for changes.

    SafetyError (naming what is still missing) after `timeout_s`; WaitCancelled when `stop` is set.
    """
    deadline = time.monotonic() + timeout_s
    shown: dict[str, str | None] = {}
    while True:
        if stop is not None and stop.is_set():
            raise WaitCancelled("stopped while waiting for the vehicles to be ready")
        pending = {}
        for role, link in links.items():
            why = link.not_ready()
            if why is not None:
                pending[role] = why
            if shown.get(role, "") != why:
                shown[role] = why
                if why is not None:
                    events.log("waiting", role=role, sysid=link.sysid, what=why)
                    if on_wait is not None:
                        on_wait(role, why)
        if not pending:
            return
        if time.monotonic() > deadline:
            role, why = next(iter(pending.items()))
            raise SafetyError(
                f"the {role} is not ready after {timeout_s:g} s: still waiting for {why} "
                "(flight.preflight_timeout_s)"
            )
        next(iter(links.values())).wait_update(0.25)


def check_param_names(
    links: dict[str, VehicleLink], events: Any, written: dict[str, float]
) -> dict[str, list[str]]:
    """Every parameter in `written` must be one the vehicle's firmware has (its PARAM_REQUEST_LIST):
    returns role -> unknown names (all empty), SafetyError naming them otherwise."""
    unknown: dict[str, list[str]] = {}
    for role, link in links.items():
        names = link.param_names()
        missing = sorted(set(written) - names)
        unknown[role] = missing
        sysid_name = next((n for n in ("MAV_SYSID", "SYSID_THISMAV") if n in names), None)
        events.log(
            "param_names",
            role=role,
            sysid=link.sysid,
            count=len(names),
            unknown=missing,
            sysid_param=sysid_name,
        )
        if missing:
            raise SafetyError(
                f"the {role}'s firmware does not know {len(missing)} parameter(s) lfscan set: {', '.join(missing[:5])}"
            )
    return unknown


def check_gcs_failsafe(
    links: dict[str, VehicleLink], events: Any, policy: str, link_timeout_s: float
) -> None:
    """FS_GCS_ENABLE on every vehicle before arming: the vehicle's own way home if lfscan dies.

    `policy` (GCS_FAILSAFE_POLICIES): require (SafetyError for a vehicle without one), set (switch
    it on, FS_GCS_TIMEOUT after lfscan's own `link_timeout_s`), override (fly anyway, warned).
    """
    for role, link in links.items():
        try:
            val = link.get_param("FS_GCS_ENABLE", timeout_s=3.0)
        except FlightError:
            val = None
        if policy == "set":
            try:
                if val is None or val < 1:
                    link.set_param("FS_GCS_ENABLE", 1)
                    val = 1.0
                # lfscan's own link-loss handling (hold, then both home after link_timeout_s) acts
                # first; the vehicle's failsafe is the backstop for a dead lfscan.
                want_s = round(link_timeout_s + 5.0)
                if link.get_param("FS_GCS_TIMEOUT", timeout_s=3.0) < want_s:
                    link.set_param("FS_GCS_TIMEOUT", want_s)
            except FlightError as e:
                events.log("gcs_failsafe_unavailable", role=role, sysid=link.sysid, reason=str(e))
                continue
        events.log("gcs_failsafe", role=role, sysid=link.sysid, fs_gcs_enable=val)
        if val is None or val < 1:
            if policy == "override":
                events.log(
                    "gcs_failsafe_off",
                    role=role,
                    sysid=link.sysid,
                    fs_gcs_enable=val,
                    reason="--no-gcs-failsafe-ok: the vehicle will hover if lfscan dies",
                )
                continue
            raise SafetyError(
                f"the {role} (system {link.sysid}) has no GCS failsafe (FS_GCS_ENABLE = "
                f"{'unknown' if val is None else f'{val:g}'}): if lfscan died it would hover with nobody in "
                "control; set FS_GCS_ENABLE 1 (RTL) on the vehicle, or pass --no-gcs-failsafe-ok"
            )
