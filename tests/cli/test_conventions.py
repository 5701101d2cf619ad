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


def test_there_are_commands() -> None:
    assert len(_commands()) >= 1


@pytest.mark.parametrize("path", _commands(), ids=lambda p: " ".join(p))
def test_command_has_help_with_example(run_cli, path: tuple[str, ...]) -> None:
    r = run_cli(*path, "--help")
    assert r.code == 0, r.err
    assert "Usage:" in r.out
    assert re.search(r"lfscan " + re.escape(" ".join(path)), r.out.split("Usage:", 1)[1]), (
        f"help of 'lfscan {' '.join(path)}' shows no example"
    )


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
