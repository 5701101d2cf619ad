"""A flight on an embedded simulator that falls behind real time is told so (events.jsonl, CLI warning)."""

from __future__ import annotations

import time

import pytest

from lfscan_cli.cli.fly_cmd import _event_line
from lfscan_cli.flight.fly import fly_sitl
from lfscan_cli.flight.mission import FlightConfig
from lfscan_cli.flight.runlog import read_events
from tests.flight.conftest import FAST_SIM, free_udp_pair


@pytest.mark.slow
def test_a_lagging_simulator_is_logged_and_shown_as_a_warning(small_inputs, tmp_path) -> None:
    inputs, _ = small_inputs

    def slow_down(sim) -> None:  # 100 ms per vehicle every loop turn: the streams fall below their rates
        for v in sim.vehicles.values():

            def send_due(now: float, orig=v.send_due) -> None:
                time.sleep(0.1)
                orig(now)

            v.send_due = send_due

    res = fly_sitl(
        inputs,
        tmp_path / "run",
        seed=1,
        sim_overrides={**FAST_SIM, "udp_port_base": free_udp_pair()},
        config=FlightConfig(max_steps=1, step_timeout_s=20.0, land_timeout_s=90.0),
        sim_hook=slow_down,
    )
    assert res.exit_code == 0, res.message
    slow = [e for e in read_events(tmp_path / "run" / "events.jsonl") if e["kind"] == "sim_clock_slow"]
    assert slow and slow[0]["telemetry_factor"] < 0.9 and slow[0]["vehicles"] == 2
    line = _event_line(slow[0], 1, terminal=False)
    assert line is not None and line.startswith("warning: the simulator falls behind real time")
