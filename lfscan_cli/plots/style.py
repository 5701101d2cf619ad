"""One look for every lfscan figure: role colours, column-width sizes, fonts, file formats.

The leader is always blue and the follower always vermillion (Okabe-Ito, safe for colour-blind
readers and in greyscale print); measured voxels are always bluish green. Sizes are a journal
column (3.5 in) or the full page width (7.16 in) with 8-pt text, so a figure dropped into a paper
at 100 % reads as it does here. The format is the output file's extension: PNG (300 dpi), SVG, PDF.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any

from lfscan_cli.errors import ConfigError

LEADER_COLOR = "#0072B2"
FOLLOWER_COLOR = "#D55E00"
MEASURED_COLOR = "#009E73"
FREE_COLOR = "#CCCCCC"
NEUTRAL_COLOR = "#000000"

COLUMN_IN = 3.5
PAGE_IN = 7.16
FORMATS = (".png", ".svg", ".pdf")
PNG_DPI = 300

RC: dict[str, Any] = {
    "font.size": 8,
    "axes.titlesize": 8,
    "axes.labelsize": 8,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "legend.fontsize": 7,
    "figure.titlesize": 9,
    "lines.linewidth": 1.2,
    "axes.linewidth": 0.6,
    "grid.linewidth": 0.4,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.02,
    "svg.fonttype": "none",  # SVG text stays text (editable, searchable)
    "pdf.fonttype": 42,  # TrueType in PDF: journals' checkers refuse Type 3 fonts
}


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def figure_style() -> Any:
    """Apply the lfscan rc settings for the figures drawn inside the block."""
    plt = pyplot()
    with plt.rc_context(RC):
        yield plt


def check_format(path: Path) -> Path:
    """`path` if its extension is a figure format lfscan writes, else a ConfigError."""
    if path.suffix.lower() not in FORMATS:
        raise ConfigError(f"unsupported figure format {path.suffix!r} (use {', '.join(FORMATS)})")
    return path


def default_ext(options: dict[str, Any]) -> str:
    """The extension for files named by lfscan (`--format`, default png), with its dot."""
    fmt = str(options.get("format") or "png").lower().lstrip(".")
    check_format(Path(f"x.{fmt}"))
    return f".{fmt}"


def save(fig: Any, path: Path) -> Path:
    """Write `fig` to `path` in the format of its extension and close it."""
    check_format(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=PNG_DPI)
    finally:
        pyplot().close(fig)
    return path
