"""Every command has help with an example and appears in the README; errors are one line."""

from __future__ import annotations

import re

import pytest
import typer

from lfscan_cli.cli.main import app
from tests.conftest import REPO_ROOT


def _commands() -> list[tuple[str, ...]]:
    cmd = typer.main.get_command(app)
    out: list[tuple[str, ...]] = []

    def walk(c, path: tuple[str, ...]) -> None:
        subs = getattr(c, "commands", None)
        if subs:
            for name, sub in subs.items():
                walk(sub, (*path, name))
        else:
            out.append(path)

    walk(cmd, ())
    return out


# The commands DESIGN.md promises (others may add more; none of these may go missing).
CORE_COMMANDS = {
    ("train",),
    ("eval",),
    ("sweep",),
    ("sim",),
    ("fly",),
    ("orbit",),
    ("rtl",),
    ("latency",),
    ("plot",),
    ("logs",),
    ("world", "generate"),
    ("world", "info"),
}


def test_the_designed_commands_exist() -> None:
    missing = CORE_COMMANDS - set(_commands())
    assert not missing, f"commands missing from the app: {sorted(missing)}"


@pytest.mark.parametrize("path", _commands(), ids=lambda p: " ".join(p))
def test_command_has_help_with_example(run_cli, path: tuple[str, ...]) -> None:
    from tests.cli.test_help_examples import examples_in

    r = run_cli(*path, "--help")
    assert r.code == 0, r.err
    assert r.out.startswith(f"Usage: lfscan {' '.join(path)} ")
    # An example is a line under "Example(s):" that runs this very command (the usage line does not count).
    own = [ex for ex in examples_in(r.out) if re.match(rf"lfscan {re.escape(' '.join(path))}( |$)", ex)]
    assert own, f"help of 'lfscan {' '.join(path)}' shows no example of itself"


@pytest.mark.parametrize("path", _commands(), ids=lambda p: " ".join(p))
def test_help_lists_debug_and_no_raw_types(run_cli, path: tuple[str, ...]) -> None:
    out = run_cli(*path, "--help").out
    assert re.search(r"^  --debug ", out, re.M), "--debug is not listed"
    usage = out.splitlines()[0]
    assert "{" not in usage, usage  # typer's {name} for required arguments
    assert "<list[" not in out and "| None" not in out


@pytest.mark.parametrize("path", _commands(), ids=lambda p: " ".join(p))
def test_command_in_readme(path: tuple[str, ...]) -> None:
    readme = (REPO_ROOT / "README.md").read_text()
    assert f"lfscan {' '.join(path)}" in readme


def test_version(run_cli) -> None:
    from lfscan_cli import __version__

    r = run_cli("--version")
    assert r.code == 0 and __version__ in r.out


def test_unknown_command_is_one_line_exit_1(run_cli) -> None:
    r = run_cli("no-such-command")
    assert r.code == 1
    assert len(r.err.strip().splitlines()) == 1 and "Traceback" not in r.err


def test_bad_option_is_one_line_exit_1(run_cli) -> None:
    r = run_cli("plot", "--no-such-option")
    assert r.code == 1
    assert len(r.err.strip().splitlines()) == 1


def test_library_error_is_one_line_and_debug_shows_traceback(run_cli, tmp_path) -> None:
    r = run_cli("plot", str(tmp_path / "missing"))
    assert r.code == 1 and len(r.err.strip().splitlines()) == 1
    assert r.err.startswith("lfscan: error:")
    r = run_cli("plot", str(tmp_path / "missing"), "--debug")
    assert r.code == 1 and "Traceback" in r.err
