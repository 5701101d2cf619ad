"""`lfscan sim` on the command line: scripted runs with --duration-s, JSON output, bad input."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT
from tests.sim.conftest import free_tcp_port, free_udp_base


def test_sim_runs_for_duration_and_prints_connection_json(run_cli, tmp_path) -> None:
    base = free_udp_base(2)
    r = run_cli(
        "sim", "--vehicles", "2", "--port-base", base, "--duration-s", "1.0", "--gps-warmup-s", "0.2",
        "--logs", tmp_path / "logs", "--loss-pct", "0,10", "--outage", "2:0.5:0.2", "--json",
    )  # fmt: skip
    assert r.code == 0, r.err
    doc = r.json()
    assert doc["transport"] == "udp"
    assert [v["url"] for v in doc["vehicles"]] == [f"udpin://0.0.0.0:{base}", f"udpin://0.0.0.0:{base + 1}"]
    assert all(v["log_bin"].endswith(f"-sys{v['sysid']}.BIN") for v in doc["vehicles"])
    assert (tmp_path / "logs" / "00000001-sys2.BIN").stat().st_size > 1000
    assert "vehicle 2: sent" in r.err


def test_sim_table_output_tcp_no_logs(run_cli) -> None:
    port = free_tcp_port()
    r = run_cli("sim", "--tcp", "--vehicles", "1", "--port-base", port, "--duration-s", "0.3", "--no-logs")
    assert r.code == 0, r.err
    assert f"tcpout://127.0.0.1:{port}" in r.out


def test_sim_bad_input_is_one_line_exit_1(run_cli, tmp_path) -> None:
    for args in (
        ("--world", tmp_path / "w.npz", "--seed", "1"),
        ("--home", "1,2"),
        ("--loss-pct", "1,2,3"),
        ("--outage", "5:1:1"),
        ("--offset-m", "x,y"),
        ("--home", "91,0,0"),
        ("--home", "0,-181,0"),
        ("--home", "nan,0,0"),
        ("--host", "999.1.1.1"),
        ("--speed-m-s", "-1"),
        ("--response-delay-s", "inf"),
    ):
        r = run_cli("sim", "--no-logs", "--duration-s", "0.1", *args)
        assert r.code == 1, args
        assert len(r.err.strip().splitlines()) == 1 and r.err.startswith("lfscan: error:"), r.err


def test_sim_port_in_use_is_one_line_exit_1(run_cli) -> None:
    blocker = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        r = run_cli(
            "sim", "--tcp", "--vehicles", "1", "--port-base", port, "--duration-s", "0.2", "--no-logs"
        )
    finally:
        blocker.close()
    assert r.code == 1 and "already in use" in r.err and len(r.err.strip().splitlines()) == 1


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sim_stops_cleanly_on_ctrl_c_and_sigterm(tmp_path, sig) -> None:
    base = free_udp_base(1)
    cmd = [sys.executable, "-m", "lfscan_cli", "sim", "--vehicles", "1", "--port-base", str(base)]
    cmd += ["--gps-warmup-s", "0.1", "--logs", str(tmp_path)]
    # Restore the default SIGINT action: a shell without job control starts children ignoring it.
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        line = p.stderr.readline()  # "running; Ctrl-C to stop" once the simulator is up
        assert "running" in line or "logs in" in line, line
        p.send_signal(sig)
        out, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert "udpin://0.0.0.0:" in out
    # The logs were closed properly: the truth file ends with a complete line.
    truth = next(tmp_path.glob("*-sys1.truth.jsonl")).read_text()
    assert truth.endswith("\n")
