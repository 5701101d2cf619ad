"""Fixtures of the fuzz suite: the CLI worker (subprocess, memory cap, time limit) and seed inputs.

Budget: LFSCAN_FUZZ_EXAMPLES inputs per kind (default 6: the whole suite well under 60 s on a quiet
machine); LFSCAN_FUZZ_TIMEOUT_S per CLI call (default 20); LFSCAN_FUZZ_MEM_MB of address space
above the worker's imports (default 1536). The number of inputs tried per kind is printed at the end
of the run and written to $LFSCAN_FUZZ_REPORT when set.
"""

from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = int(os.environ.get("LFSCAN_FUZZ_EXAMPLES", "6"))
TIMEOUT_S = float(os.environ.get("LFSCAN_FUZZ_TIMEOUT_S", "20"))
MEM_MB = int(os.environ.get("LFSCAN_FUZZ_MEM_MB", "1536"))
TRIED: Counter[str] = Counter()
"""Inputs tried per kind (this run)."""


@dataclass
class Call:
    args: list[str]
    code: int
    err: str
    seconds: float
    killed: str | None = None


class Worker:
    """One long-lived `python -m tests.fuzz.worker` (imports paid once); restarted after a kill."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None
        self.cap_bytes = 0

    def _start(self) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.fuzz.worker", str(MEM_MB)],
            cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            text=True, bufsize=1,
        )  # fmt: skip
        hello = self._line(120.0)
        if hello is None:
            raise RuntimeError("the fuzz worker did not start (imports failed or took over 120 s)")
        self.cap_bytes = json.loads(hello)["cap_bytes"]

    def _line(self, timeout_s: float) -> str | None:
        assert self.proc is not None and self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        try:
            if not sel.select(timeout_s):
                return None
            line = self.proc.stdout.readline()
            return line or None
        finally:
            sel.close()

    def run(self, *args: object) -> Call:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        assert self.proc is not None and self.proc.stdin is not None
        argv = [str(a) for a in args]
        t = time.perf_counter()
        self.proc.stdin.write(json.dumps({"args": argv}) + "\n")
        self.proc.stdin.flush()
        line = self._line(TIMEOUT_S)
        if line is None:
            dead = self.proc.poll() is not None
            self.close()
            why = "the worker died (over the memory limit or a crash)" if dead else f"over {TIMEOUT_S:g} s"
            return Call(argv, -9, "", time.perf_counter() - t, killed=why)
        r = json.loads(line)
        return Call(argv, r["code"], r["err"], r["s"])

    def close(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            self.proc = None


@pytest.fixture(scope="session")
def cli_worker():
    w = Worker()
    yield w
    w.close()


def check_call(c: Call) -> None:
    """The contract: exit 0 or 1, one stderr line on 1, never an internal error, within the limits."""
    assert c.killed is None, f"lfscan {' '.join(c.args)}: {c.killed}"
    err_lines = [x for x in c.err.splitlines() if x.strip()]
    assert "internal error" not in c.err and "Traceback" not in c.err, f"lfscan {' '.join(c.args)}:\n{c.err}"
    assert c.code in (0, 1), f"lfscan {' '.join(c.args)} exited {c.code}:\n{c.err}"
    if c.code == 1:
        assert len(err_lines) == 1, f"lfscan {' '.join(c.args)}: {len(err_lines)} stderr lines:\n{c.err}"


def pytest_terminal_summary(terminalreporter) -> None:
    if not TRIED:
        return
    line = ", ".join(f"{k} {v}" for k, v in sorted(TRIED.items()))
    terminalreporter.write_line(f"fuzz inputs tried per kind: {line} (total {sum(TRIED.values())})")
    report = os.environ.get("LFSCAN_FUZZ_REPORT")
    if report:
        Path(report).write_text(json.dumps(dict(TRIED), indent=2) + "\n")
