"""The `lfscan` typer app and the entry point that applies the error conventions."""

from __future__ import annotations

import importlib
import sys
import traceback
import warnings

import typer

try:  # typer >= 0.24 vendors click
    from typer._click import exceptions as click_exc
except ImportError:  # pragma: no cover
    from click import exceptions as click_exc  # type: ignore[no-redef]

from lfscan_cli import __version__
from lfscan_cli.errors import LfscanError

app = typer.Typer(
    name="lfscan",
    help=(
        "Mission toolkit for a leader-follower UAV pair scanning a 3D volume: train the coverage "
        "policy (PPO), fly the pair over MAVLink, and measure the follower's lag from logs.\n\n"
        "Example: lfscan fly --sitl"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

# Each command module has `register(app)`. Keep one line per module.
COMMAND_MODULES = [
    "lfscan_cli.cli.plot_cmd",
    "lfscan_cli.cli.logs_cmd",
    "lfscan_cli.cli.latency_cmd",
    "lfscan_cli.cli.sim_cmd",
    "lfscan_cli.cli.world_cmd",
    "lfscan_cli.cli.train_cmd",
    "lfscan_cli.cli.eval_cmd",
    "lfscan_cli.cli.sweep_cmd",
    "lfscan_cli.cli.fly_cmd",
    "lfscan_cli.cli.gas_cmd",
    "lfscan_cli.cli.export_cmd",
]


def _version(value: bool) -> None:
    if value:
        sys.stdout.write(f"lfscan {__version__}\n")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Show the version and exit."
    ),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
) -> None:
    """Mission toolkit for a leader-follower UAV pair."""


for _mod in COMMAND_MODULES:
    importlib.import_module(_mod).register(app)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 1 user error, 130 interrupted)."""
    args = list(sys.argv[1:] if argv is None else argv)
    # --debug is accepted anywhere on the line, not only before the command.
    debug = "--debug" in args
    args = [a for a in args if a != "--debug"]
    try:
        from lfscan_cli.cli.help_conventions import command

        with warnings.catch_warnings():
            # A library's warning is one line like every other message, not file:line plus source.
            warnings.showwarning = _show_warning
            rv = command(app)(args=args, prog_name="lfscan", standalone_mode=False)
        return int(rv) if isinstance(rv, int) else 0
    except LfscanError as e:
        if debug:
            traceback.print_exc()
        sys.stderr.write(f"lfscan: error: {_one_line(str(e))}\n")
        return 1
    except (KeyboardInterrupt, typer.Abort):
        if debug:
            traceback.print_exc()
        sys.stderr.write("lfscan: interrupted\n")
        return 130
    except typer.Exit as e:
        return int(e.exit_code)
    except click_exc.NoArgsIsHelpError as e:
        sys.stdout.write(e.format_message() + "\n")
        return 0
    except click_exc.UsageError as e:
        if debug:
            traceback.print_exc()
        hint = f" (see '{e.ctx.command_path} --help')" if e.ctx is not None else ""
        sys.stderr.write(f"lfscan: error: {_one_line(e.format_message())}{hint}\n")
        return 1
    except click_exc.ClickException as e:
        sys.stderr.write(f"lfscan: error: {_one_line(e.format_message())}\n")
        return 1
    except SystemExit as e:
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except BrokenPipeError:
        return 0
    except Exception as e:  # noqa: BLE001 - the user gets one line; --debug gives the rest
        if debug:
            traceback.print_exc()
        hint = "" if debug else " (rerun with --debug)"
        sys.stderr.write(f"lfscan: internal error: {type(e).__name__}: {_one_line(str(e))}{hint}\n")
        return 1


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    sys.stderr.write(f"lfscan: warning: {_one_line(str(message))}\n")


def _one_line(msg: str) -> str:
    return " ".join(msg.split())


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
