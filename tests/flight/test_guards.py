"""Fast checks (no flight): never overwrite, bounded safety values, what the relay lets through,
what a killed run looks like, the return altitudes' bound. Each well under a second."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from lfscan_cli.errors import SafetyError


def _one_line_error(r) -> None:
    assert r.code == 1, (r.out, r.err)
    assert len(r.err.strip().splitlines()) == 1 and r.err.startswith("lfscan: error:"), r.err


@pytest.fixture
def in_tmp(tmp_path, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_out_folders_and_files_are_never_overwritten(run_cli, in_tmp) -> None:
    run = in_tmp / "train-run"
    run.mkdir()
    (run / "summary.json").write_text('{"kind": "training"}')
    for cmd in (
        ("fly", "--sitl", "--baseline", "greedy", "--out", run),
        ("orbit", "--cw", "--yes", "--leader", "udpin://0.0.0.0:24571", "--follower", "udpin://0.0.0.0:24572", "--out", run),
        ("rtl", "--yes", "--leader", "udpin://0.0.0.0:24571", "--follower", "udpin://0.0.0.0:24572", "--out", run),
    ):  # fmt: skip
        r = run_cli(*cmd)
        _one_line_error(r)
        assert "not empty" in r.err and "--force" in r.err, r.err
    assert (run / "summary.json").read_text() == '{"kind": "training"}'
    w = in_tmp / "world.npz"
    assert run_cli("world", "generate", "--seed", "1", "-o", w).code == 0
    before = w.read_bytes()
    r = run_cli("world", "generate", "--seed", "2", "-o", w)
    _one_line_error(r)
    assert "exists" in r.err and w.read_bytes() == before
    assert (
        run_cli("world", "generate", "--seed", "2", "-o", w, "--force").code == 0 and w.read_bytes() != before
    )


@pytest.mark.parametrize(
    "table, key",
    [
        ("[flight]\nfollower_rate_hz = 1e9\n", "flight.follower_rate_hz"),
        ("[flight]\nresend_s = 1e-9\n", "flight.resend_s"),
        ("[flight]\nrtl_stagger_m = 150\n", "flight.rtl_stagger_m"),
        ("[flight]\nrtl_stagger_m = 1e30\n", "flight.rtl_stagger_m"),
        ("[flight]\nstep_timeout_s = nan\n", "flight.step_timeout_s"),
        ("[safety]\nmax_target_age_s = -1\n", "safety.max_target_age_s"),
        ("[safety]\nmax_target_age_s = nan\n", "safety.max_target_age_s"),
        ("[safety]\nmax_target_age_s = inf\n", "safety.max_target_age_s"),
        ("[safety]\ngeofence_margin_m = -inf\n", "safety.geofence_margin_m"),
    ],
)
def test_flight_and_safety_values_are_bounded(run_cli, in_tmp, table, key) -> None:
    cfg = in_tmp / "c.toml"
    cfg.write_text(table)
    r = run_cli("fly", "--sitl", "--baseline", "greedy", "--config", cfg)
    _one_line_error(r)
    assert key in r.err and "[" in r.err, r.err  # the key and its range
    assert not (in_tmp / "runs").exists()


def test_options_name_themselves_and_choices_show(run_cli, in_tmp) -> None:
    r = run_cli("fly", "--sitl", "--baseline", "greedy", "--max-steps", "0")
    _one_line_error(r)
    assert "--max-steps" in r.err and "flight.max_steps" not in r.err
    for cmd in ("fly", "orbit", "rtl"):
        h = run_cli(cmd, "--help").out
        assert "--debug" in h and "--signing-key" in h, cmd
    h = run_cli("fly", "--help").out
    assert "mirror|predictive" in h and "random|lawnmower|greedy" in h and "--gcs-out" in h
    r = run_cli("rtl", "--yes", "--leader", "udpin://0.0.0.0:24575", "--follower", "udpin://0.0.0.0:24575")
    _one_line_error(r)
    assert "same link" in r.err  # --yes is accepted by rtl as by fly and orbit
    r = run_cli("fly", "--sitl", "--baseline", "greedy", "--gcs-out", "qgc:14550")
    _one_line_error(r)
    assert "udp:HOST:PORT" in r.err


def test_return_altitudes_stay_inside_the_mission_volume() -> None:
    from lfscan_cli.flight.launch import return_altitudes_m
    from lfscan_cli.flight.safety import Shield
    from lfscan_cli.world import World

    occ = np.zeros((10, 10, 16), dtype=bool)  # 64 m of grid at 4 m voxels
    occ[:, :, :3] = True
    occ[5, 5, :8] = True  # a 32 m tower
    world = World(occupied=occ, voxel_m=4.0, origin_lla=(47.0, 8.0, 400.0))
    shield = Shield(world)
    assert return_altitudes_m(world, shield, [12.0, 12.0], None) == [24.0, 28.0]
    with pytest.raises(SafetyError, match="rtl_stagger_m"):
        return_altitudes_m(world, shield, [12.0, 12.0], 40.0)


def test_relay_passes_only_valid_frames_of_its_vehicle() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as m

    from lfscan_cli.flight.relay import Relay
    from lfscan_cli.mavlink_signing import SignedLink, key_from_passphrase

    class NoTlog:
        frames: list = []

        def write(self, fr, t=None):
            self.frames.append(fr)

    def frame(sysid: int, bad: bool = False) -> bytes:
        fr = bytearray(
            m.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(
                m.MAVLink(None, srcSystem=sysid, srcComponent=1)
            )
        )
        if bad:
            fr[-1] ^= 1
        return bytes(fr)

    r = Relay("udpin://127.0.0.1:0", NoTlog(), sysid=1)
    good = r._from_vehicle(frame(1), 0.0, ("10.0.0.1", 14550), None)
    assert good == [frame(1)] and r.stats.peer == "10.0.0.1:14550"
    assert r._from_vehicle(frame(1, bad=True), 0.0, ("10.6.6.6", 1), None) == []
    assert r._from_vehicle(frame(3), 0.0, ("10.6.6.6", 1), None) == []
    assert r._from_vehicle(os.urandom(40), 0.0, ("10.6.6.6", 1), None) == []
    st = r.stats
    assert (st.bad_crc_frames, st.foreign_frames, st.junk_datagrams, st.other_autopilots) == (1, 1, 3, {3})
    assert st.peer == "10.0.0.1:14550"  # the strangers never became the peer
    key = key_from_passphrase("k")
    rs = Relay("udpin://127.0.0.1:0", NoTlog(), sysid=1, signing_key=key)
    assert rs._from_vehicle(frame(1), 0.0, ("10.0.0.1", 1), None) == []  # unsigned: refused
    signed = SignedLink(key, link_id=5).sign(frame(1))
    assert rs._from_vehicle(signed, 0.0, ("10.0.0.1", 1), None) == [signed]
    other = SignedLink(key_from_passphrase("x"), link_id=5).sign(frame(1))
    assert rs._from_vehicle(other, 0.0, ("10.0.0.1", 1), None) == []
    assert (rs.stats.unsigned_frames, rs.stats.bad_signature_frames) == (1, 1)
    out = rs._to_vehicle(frame(255), 0.0)
    assert out != frame(255) and SignedLink(key).verify(out).value == "ok"


def test_a_killed_run_is_recognisable(tmp_path) -> None:
    import subprocess
    import sys

    from lfscan_cli.flight.report import run_status, write_summary

    write_summary(tmp_path, {"status": "flying", "steps": 2})
    assert run_status(tmp_path) == "flying"  # this process is alive
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    doc = json.loads((tmp_path / "summary.json").read_text())
    doc["pid"] = p.pid
    (tmp_path / "summary.json").write_text(json.dumps(doc))
    assert run_status(tmp_path) == "killed"
    write_summary(tmp_path, {"status": "done"})
    assert run_status(tmp_path) == "done"
