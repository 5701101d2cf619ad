"""`fly --continue RUN --gas PLUME`: the campaign's beams are carried on only from a run of the same plume.

Cheap (about 2 s, no flight): run folders as earlier flights left them (coverage.npz of the small
world, a beams.csv, summary.json in this version's form or an older one) and `FlyRequest.resolve()`,
the path `lfscan fly --continue` takes before anything flies. Only the plume and the sensor count, not
the env's observation or reward settings; the digests older runs stored (of the whole GasConfig as it
then was) are written here as that code computed them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.config import to_dict
from lfscan_cli.errors import FlightError
from lfscan_cli.flight.report import write_coverage
from lfscan_cli.flight.request import FlyRequest
from lfscan_cli.gas.beamsfile import BeamsWriter
from lfscan_cli.gas.config import load_gas_config

PLUME = """
[gas]
seed = 3
{extra}

[[gas.sources]]
north_m = 8.0
east_m = 5.0
height_m = 10.0
rate_g_s = 2.0

[gas.wind]
speed_mps = 3.0
from_deg = {from_deg}
"""

# GasConfig's fields added after fly --continue first stored a plume digest (6945207), by version.
ADDED_WITH_ENV_GAS = ("r_gas_log", "observe", "episode")  # afdf819
ADDED_WITH_FRAME = ("observe_frame", "r_gas_found", "r_gas_high")  # 6c65bb1


def old_digest(config, dropped=()) -> str:
    """The digest flight/report.py stored until this version: of the whole config, as that version had it."""
    doc = {k: v for k, v in to_dict(config).items() if k not in dropped}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def plume_file(tmp_path: Path, from_deg: float = 180.0, extra: str = "") -> Path:
    p = tmp_path / f"plume-{from_deg:g}-{abs(hash(extra))}.toml"
    p.write_text(PLUME.format(from_deg=from_deg, extra=extra))
    return p


@pytest.fixture
def earlier_run(tmp_path, small_toml):
    """make(summary_gas, **top) -> a run folder of the small world with 2 beams and that summary."""
    cfg = small_toml(steps=3)
    world = FlyRequest(sitl=True, baseline="greedy", config_file=cfg).resolve().inputs.world
    n = [0]

    def make(gas: dict | str | None, **top) -> Path:
        n[0] += 1
        run = tmp_path / f"run{n[0]}"
        run.mkdir()
        write_coverage(run, world, np.zeros(world.shape, dtype=bool), np.zeros(3, dtype=np.int64), [], {})
        with BeamsWriter(run / "beams.csv") as w:
            for t in (1.0, 2.0):
                w.write([t], [world.origin_lla], [world.origin_lla], [12.0])
        doc = {"run_dir": str(run), "status": "done", **top}
        if gas is not None:
            doc["gas"] = gas
        (run / "summary.json").write_text(json.dumps(doc))
        return run

    make.config = cfg
    return make


def resolve(earlier_run, run: Path, plume: Path, tmp_path: Path):
    return FlyRequest(
        sitl=True, baseline="greedy", config_file=earlier_run.config, gas_file=plume, continue_run=run,
        out=tmp_path / "next",
    ).resolve()  # fmt: skip


@pytest.mark.parametrize("dropped", [ADDED_WITH_ENV_GAS + ADDED_WITH_FRAME, ADDED_WITH_FRAME, ()])
def test_a_run_recorded_by_an_older_version_continues_with_its_plume(earlier_run, tmp_path, dropped) -> None:
    """Runs from before the env's gas settings, before observe_frame, and of session 4 (whole config)."""
    plume = plume_file(tmp_path)
    run = earlier_run({"plume": str(plume), "plume_digest": old_digest(load_gas_config(plume), dropped)})
    plan = resolve(earlier_run, run, plume, tmp_path)
    assert len(plan.inputs.campaign_beams) == 2 and plan.inputs.info["continues"]["beams"] == 2
    # The same plume from a file that also sets env-only settings (a training config's [gas]).
    training = plume_file(tmp_path, extra="observe = true\nr_gas_log = 2.0\nr_gas_found = 20.0")
    assert len(resolve(earlier_run, run, training, tmp_path).inputs.campaign_beams) == 2


def test_an_older_run_of_another_plume_is_refused_in_one_line(earlier_run, tmp_path) -> None:
    theirs = load_gas_config(plume_file(tmp_path, 90.0))
    run = earlier_run({"plume": "east.toml", "plume_digest": old_digest(theirs, ADDED_WITH_FRAME)})
    with pytest.raises(FlightError, match="another plume") as e:
        resolve(earlier_run, run, plume_file(tmp_path), tmp_path)
    assert "\n" not in str(e.value) and "east.toml" in str(e.value)
    assert not (tmp_path / "next").exists()


def test_this_versions_runs_compare_the_plume_and_sensor_only(earlier_run, tmp_path) -> None:
    from lfscan_cli.flight.report import gas_config_digest, plume_record

    training = load_gas_config(plume_file(tmp_path, extra="observe = true\nobserve_frame = true"))
    run = earlier_run({"plume": "t.toml", "plume_digest": gas_config_digest(training),
                       "plume_config": plume_record(training)})  # fmt: skip
    plume = plume_file(tmp_path)
    assert gas_config_digest(load_gas_config(plume)) == gas_config_digest(training)
    assert len(resolve(earlier_run, run, plume, tmp_path).inputs.campaign_beams) == 2
    # Another seed is another draw of the same plume's turbulence and noise: the same plume.
    redrawn = tmp_path / "redrawn.toml"
    redrawn.write_text(plume.read_text().replace("seed = 3", "seed = 11"))
    assert len(resolve(earlier_run, run, redrawn, tmp_path).inputs.campaign_beams) == 2
    # Another wind, or another sensor, is another set of beams: refused, naming what differs.
    with pytest.raises(FlightError, match=r"another plume \(t.toml: wind.from_deg 180.0 there, 90.0 here\)"):
        resolve(earlier_run, run, plume_file(tmp_path, 90.0), tmp_path)
    noisy = plume_file(tmp_path, extra="[gas.sensor]\nnoise_ppm_m = 3.0")
    with pytest.raises(FlightError, match="sensor.noise_ppm_m 1.0 there, 3.0 here"):
        resolve(earlier_run, run, noisy, tmp_path)
    # A field added to the plume's tables later is not in the record: it counts as its default.
    rec = plume_record(training)
    del rec["wind"]["min_transport_height_m"]
    later = earlier_run({"plume": "t.toml", "plume_config": rec})
    assert len(resolve(earlier_run, later, plume, tmp_path).inputs.campaign_beams) == 2


def test_a_killed_run_and_a_sortie_without_gas_still_name_their_plume(earlier_run, tmp_path) -> None:
    from lfscan_cli.flight.report import gas_config_digest

    east = load_gas_config(plume_file(tmp_path, 90.0))
    killed = earlier_run("east.toml", status="flying", gas_plume_digest=gas_config_digest(east))
    with pytest.raises(FlightError, match="another plume"):
        resolve(earlier_run, killed, plume_file(tmp_path), tmp_path)
    assert len(resolve(earlier_run, killed, plume_file(tmp_path, 90.0), tmp_path).inputs.campaign_beams) == 2
    # A sortie flown without --gas carried the east plume's beams on: continuing it with another is refused.
    carrier = earlier_run({"beams": 0, "beams_carried": 2}, continues={"run_dir": str(killed)})
    with pytest.raises(FlightError, match="another plume"):
        resolve(earlier_run, carrier, plume_file(tmp_path), tmp_path)
