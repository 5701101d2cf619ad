"""Shared fixtures: run the CLI in-process and capture its streams."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings

# CI (CI=true) draws the same property-test examples on every run, so a submission's gate does not
# depend on luck; local runs keep exploring new examples.
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    settings.load_profile("ci")

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_path(name: str) -> Path:
    """A folder of the workplace's shared data: $LFSCAN_SHARED/NAME, <root>/../shared/NAME or
    /work/shared/NAME, the first that exists (the first candidate when none does, for skip reasons)."""
    candidates = [REPO_ROOT.parent / "shared" / name, Path("/work/shared") / name]
    if os.environ.get("LFSCAN_SHARED"):
        candidates.insert(0, Path(os.environ["LFSCAN_SHARED"]) / name)
    return next((c for c in candidates if c.exists()), candidates[0])


def arducopter_binary() -> Path | None:
    """The real ArduPilot SITL binary: $LFSCAN_ARDUCOPTER, <root>/../shared/ardupilot, /work/shared/ardupilot."""
    for c in (
        os.environ.get("LFSCAN_ARDUCOPTER") or "",
        str(REPO_ROOT.parent / "shared" / "ardupilot" / "arducopter"),
        "/work/shared/ardupilot/arducopter",
    ):
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return Path(c)
    return None


NO_ARDUCOPTER = (
    "no ArduPilot arducopter binary (looked at $LFSCAN_ARDUCOPTER, ../shared/ardupilot/arducopter, "
    "/work/shared/ardupilot/arducopter)"
)
REAL_LOGS = shared_path("real-logs")


@dataclass
class CliResult:
    code: int
    out: str
    err: str

    def json(self) -> Any:
        return json.loads(self.out)


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]):
    """Call `lfscan ARGS...` in-process: returns CliResult(code, out, err)."""
    from lfscan_cli.cli.main import main

    def _run(*args: str) -> CliResult:
        capsys.readouterr()
        code = main([str(a) for a in args])
        cap = capsys.readouterr()
        return CliResult(code, cap.out, cap.err)

    return _run


@pytest.fixture
def real_logs() -> Path:
    if not REAL_LOGS.is_dir():
        pytest.skip(f"real ArduPilot logs not present at {REAL_LOGS}")
    return REAL_LOGS
