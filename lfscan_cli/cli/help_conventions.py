"""Help-text conventions applied to every command of the built app, so no command can forget them.

- `--debug` is listed in every subcommand's help (main() accepts it anywhere on the line and takes
  it out before parsing, so the listed option itself never receives a value);
- no raw Python types: a list-valued argument shows as `FILE...` (its metavar or its name), a
  repeatable option as `<str>` (its help says "repeatable"), never `<list[str]>`; required arguments
  show as `NAME`, optional ones as `[NAME]` (click's convention, not typer's `{name}`).
"""

from __future__ import annotations

import copy
import re
from typing import Any

DEBUG_HELP = "Show the full traceback on errors (also accepted anywhere on the line)."


def _leaves(cmd: Any) -> list[Any]:
    subs = getattr(cmd, "commands", None)
    if not subs:
        return [cmd]
    return [leaf for sub in subs.values() for leaf in _leaves(sub)]


def _argument_label(p: Any) -> str:
    label = p.metavar or p.name.upper()
    if p.nargs != 1 and not label.endswith("..."):
        label += "..."
    return label


def _clean_argument(p: Any) -> None:
    label = _argument_label(p)
    usage = label if p.required or p.metavar else f"[{label}]"
    base_display = p.display_type_rich
    many = p.nargs != 1
    # Instance overrides: typer renders `{inputs}...` in the usage line and `<list[str]>` as the type.
    p._usage_display_name = lambda: usage
    p._rich_display_name = lambda: label
    p.display_type_rich = lambda ctx: None if many else base_display(ctx)


def _clean_option(p: Any, ctx: Any) -> None:
    if p.metavar is not None or p.is_flag:
        return
    shown = p.display_type_rich(ctx)
    if shown and "list[" in shown:
        p.metavar = re.sub(r"list\[(.*)\]", r"\1", shown)


def finish(root: Any) -> Any:
    """Apply the conventions to the click command tree of the app (in place); returns `root`."""
    import typer

    ctx = typer.Context(root)
    debug = next(p for p in root.params if p.name == "debug")
    for cmd in _leaves(root):
        if not any("--debug" in getattr(p, "opts", ()) for p in cmd.params):
            d = copy.copy(debug)
            d.expose_value = False
            d.help = DEBUG_HELP
            cmd.params.append(d)
        for p in cmd.params:
            if p.param_type_name == "argument":
                _clean_argument(p)
            elif p.param_type_name == "option":
                _clean_option(p, ctx)
    return root


_BUILT: dict[int, Any] = {}


def command(app: Any) -> Any:
    """The app's click command with the conventions applied (built once per app)."""
    import typer

    key = id(app)
    if key not in _BUILT:
        _BUILT[key] = finish(typer.main.get_command(app))
    return _BUILT[key]
