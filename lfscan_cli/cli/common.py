"""Shared CLI conventions: --json output, tables, progress bars on a terminal only, confirmation."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print one JSON document on stdout instead of a table.")
]


def _default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o: Any) -> Any:
    """`o` with NaN and infinities as None: strict JSON (RFC 8259, jq, JavaScript) has no NaN."""
    if isinstance(o, float):
        return o if o == o and o not in (float("inf"), float("-inf")) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    return o


def print_json(obj: Any) -> None:
    """One strict JSON document on stdout (NaN and infinities become null)."""
    plain = json.loads(json.dumps(obj, default=_default, allow_nan=True))
    sys.stdout.write(json.dumps(_finite(plain), indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def print_table(title: str | None, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A readable table on stdout (rich), plain when stdout is not a terminal."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_lines=False)
    for c in columns:
        table.add_column(str(c))
    for r in rows:
        table.add_row(*[fmt(v) for v in r])
    Console(file=sys.stdout, width=max(100, _term_width())).print(table)


def print_kv(title: str | None, pairs: Sequence[tuple[str, Any]]) -> None:
    """Key/value table on stdout."""
    print_table(title, ["", "value"], [(k, v) for k, v in pairs])


def info(msg: str) -> None:
    """A human line on stderr (keeps stdout clean for --json)."""
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v != v:
            return "-"
        if v == 0 or 1e-3 <= abs(v) < 1e6:
            return f"{v:.4g}" if abs(v) < 1 else f"{v:,.3f}".rstrip("0").rstrip(".")
        return f"{v:.3e}"
    if v is None:
        return "-"
    return str(v)


def fmt_mean_ci(mean: float, lo: float, hi: float) -> tuple[str, str]:
    """A mean and its interval with the same decimals and separators: ("1,100", "[1,082, 1,117]").

    Decimals follow the interval's width (two significant digits of it), so the mean shows no more
    precision than the interval supports; a zero-width interval keeps two decimals.
    """
    import math

    vals = (mean, lo, hi)
    if not all(isinstance(v, int | float) and math.isfinite(v) for v in vals):
        return fmt(float(mean)), f"[{fmt(float(lo))}, {fmt(float(hi))}]"
    width = abs(hi - lo)
    decimals = 2 if width == 0 else max(0, min(6, 1 - math.floor(math.log10(width))))

    def f(v: float) -> str:
        return f"{v:,.{decimals}f}"

    return f(mean), f"[{f(lo)}, {f(hi)}]"


def _term_width() -> int:
    import shutil

    return shutil.get_terminal_size((100, 24)).columns


def is_terminal() -> bool:
    return sys.stderr.isatty()


@contextmanager
def progress(description: str, total: float | None, unit: str = "") -> Iterator[Any]:
    """Yield `update(completed, **fields)`; draws a rich bar on a terminal and nothing in a pipe."""
    if not is_terminal():
        yield lambda *a, **k: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    cols = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f} " + unit),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    ]
    with Progress(*cols, console=Console(file=sys.stderr), transient=False) as bar:
        task = bar.add_task(description, total=total, status="")

        def update(completed: float, status: str = "") -> None:
            bar.update(task, completed=completed, status=status)

        yield update


def confirm(question: str, assume_yes: bool) -> None:
    """Ask for a yes; with no terminal on stdin and no --yes, refuse (raise)."""
    from lfscan_cli.errors import FlightError

    if assume_yes:
        return
    if not sys.stdin.isatty():
        raise FlightError(f"{question} - refusing without confirmation (pass --yes)")
    if not typer.confirm(question, default=False, err=True):
        raise FlightError("not confirmed; nothing was sent")
