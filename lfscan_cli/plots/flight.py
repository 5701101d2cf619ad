"""Flight figures from a run folder's coverage.npz: the pair's 3D trajectories and the coverage.

`plot_trajectory` (the paper's Figure 1): 3D paths of leader and follower in local metres from the
world origin (east, north, up), start (ring) and end (square) marked, equal axes, the terrain and
obstacle top surface with its colour bar (`terrain=False` leaves it out). `plot_coverage`: the
measured volume against the world: the measured voxels in 3D over the terrain, per column the share
of free voxels measured (top view, colour bars for the share and the terrain height, both paths
drawn above the cells), and per height layer free against measured voxels. A campaign's sortie
(`fly --continue`, its coverage.npz has `measured_before`) shows the whole campaign's map, the voxels
of the earlier sorties lighter than this sortie's.

Colours and sizes come from `plots/style.py` (leader blue, follower vermillion in every figure;
column or page width). No title unless `title` is given.

Inputs: run folders (or coverage.npz files). Output: `out` None -> into the run folder
(trajectory.png / coverage.png, or `format`); a folder -> into it; a file -> that file (PNG, SVG,
PDF by extension); with several inputs and a file, the run folder's name is added to the stem.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import ConfigError
from lfscan_cli.plots.style import (
    COLUMN_IN,
    FOLLOWER_COLOR,
    FORMATS,
    FREE_COLOR,
    LEADER_COLOR,
    MEASURED_COLOR,
    PAGE_IN,
    check_format,
    default_ext,
    figure_style,
    save,
)

__all__ = ["FOLLOWER_COLOR", "FORMATS", "LEADER_COLOR", "plot_coverage", "plot_trajectory"]


def _load(p: Path) -> dict[str, np.ndarray]:
    f = p / "coverage.npz" if p.is_dir() else p
    if not f.exists():
        raise ConfigError(f"{p} has no coverage.npz (is it a flight run folder?)")
    from lfscan_cli.world.grid import MAX_VOXELS
    from lfscan_cli.world.npz import read_npz

    # No pickles, sizes checked before reading: a run folder's coverage.npz is input like any other.
    return read_npz(f, max_bytes=8 * MAX_VOXELS, error=ConfigError, what="coverage file")


def _target(inp: Path, out: Path | None, name: str, many: bool, ext: str = ".png") -> Path:
    folder = inp if inp.is_dir() else inp.parent
    if out is None:
        return folder / f"{name}{ext}"
    if out.suffix:
        check_format(out)
        return out.with_name(f"{out.stem}_{folder.name}{out.suffix}") if many else out
    return out / (f"{name}_{folder.name}{ext}" if many else f"{name}{ext}")


def _enu(ned: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(east, north, up) metres from (north, east, down)."""
    ned = np.asarray(ned, dtype=np.float64).reshape(-1, 3)
    return ned[:, 1], ned[:, 0], -ned[:, 2]


def _top_m(occ: np.ndarray, voxel_m: float) -> np.ndarray:
    """Height of the top of terrain and obstacles per column (m above the grid floor; 0 if none)."""
    z = occ.shape[2]
    return np.where(occ.any(axis=2), z - np.argmax(occ[:, :, ::-1], axis=2), 0) * voxel_m


def _terrain_cmap() -> Any:
    """matplotlib's 'terrain' without its sea blues: every column here is land."""
    import matplotlib as mpl
    from matplotlib.colors import LinearSegmentedColormap

    base = mpl.colormaps["terrain"]
    return LinearSegmentedColormap.from_list("lfscan_land", base(np.linspace(0.25, 1.0, 256)))


def _terrain(ax: Any, d: dict[str, np.ndarray], alpha: float = 0.35) -> Any:
    """The terrain and obstacle top surface; returns a mappable for its colour bar."""
    import matplotlib as mpl

    occ = d["occupied"].astype(bool)
    v = float(d["voxel_m"])
    top = _top_m(occ, v)
    nn, ee = np.meshgrid(
        (np.arange(occ.shape[0]) + 0.5) * v, (np.arange(occ.shape[1]) + 0.5) * v, indexing="ij"
    )
    cmap = _terrain_cmap()
    norm = mpl.colors.Normalize(0.0, max(float(top.max()), v))
    ax.plot_surface(
        ee,
        nn,
        top,
        cmap=cmap,
        norm=norm,
        alpha=alpha,
        linewidth=0,
        antialiased=False,
        rstride=1,
        cstride=1,
        zorder=0,
    )
    return mpl.cm.ScalarMappable(norm=norm, cmap=cmap)


def _equal(ax: Any, xs: list[np.ndarray], ys: list[np.ndarray], zs: list[np.ndarray]) -> None:
    x = np.concatenate([a for a in xs if a.size] or [np.zeros(1)])
    y = np.concatenate([a for a in ys if a.size] or [np.zeros(1)])
    z = np.concatenate([a for a in zs if a.size] or [np.zeros(1)])
    c = np.array([(x.min() + x.max()) / 2, (y.min() + y.max()) / 2, (z.min() + z.max()) / 2])
    r = max(x.max() - x.min(), y.max() - y.min(), z.max() - z.min(), 1.0) / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(max(0.0, c[2] - r), max(0.0, c[2] - r) + 2 * r)
    ax.set_box_aspect((1, 1, 1))


def _label_3d(ax: Any) -> None:
    ax.set_xlabel("east (m)", labelpad=-2)
    ax.set_ylabel("north (m)", labelpad=-2)
    ax.set_zlabel("up (m)", labelpad=-2)
    ax.tick_params(pad=-1)


# Pairs 2.. of a several-pair run (Okabe-Ito, after pair 1's blue and vermillion): (leader, follower).
PAIR_COLORS = (("#009E73", "#CC79A7"), ("#56B4E9", "#E69F00"), ("#000000", "#F0E442"))


def _roles(d: dict[str, np.ndarray]) -> list[tuple[str, str, str, str]]:
    """(key prefix, colour, label, line style) of every track: one pair, or pairs 1..K of a swarm run.

    Pair 1 keeps the leader blue and follower vermillion; pair p >= 2 gets its own colour pair, its
    follower dashed, so pairs and the two roles are told apart.
    """
    pairs = sorted(
        int(k[6:-6]) for k in d if k.startswith("leader") and k.endswith("_ned_m") and k[6:-6].isdigit()
    )
    if len(pairs) < 2:
        return [("leader", LEADER_COLOR, "leader", "-"), ("follower", FOLLOWER_COLOR, "follower", "-")]
    out = []
    for p in pairs:
        lc, fc = (LEADER_COLOR, FOLLOWER_COLOR) if p == 1 else PAIR_COLORS[(p - 2) % len(PAIR_COLORS)]
        out.append((f"leader{p}", lc, f"pair {p} leader", "-"))
        out.append((f"follower{p}", fc, f"pair {p} follower", "-" if p == 1 else "--"))
    return out


def plot_trajectory(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """3D trajectories of leader and follower (the paper's Figure 1); returns the files written.

    Options used: terrain (bool, default True): draw the terrain and obstacle top surface with its
    colour bar; title (str): a title (none by default); format: the extension of default names.
    """
    terrain = bool(options.get("terrain", True))
    title = options.get("title")
    ext = default_ext(options)
    written: list[Path] = []
    for inp in inputs:
        d = _load(Path(inp))
        target = _target(Path(inp), out, "trajectory", len(inputs) > 1, ext)
        with figure_style() as plt:
            fig = plt.figure(figsize=(COLUMN_IN, COLUMN_IN * 0.92))
            ax = fig.add_subplot(projection="3d")
            # Draw in call order (terrain, then paths): mplot3d's depth sort would hide paths under the surface.
            ax.computed_zorder = False
            xs, ys, zs = [], [], []
            mappable = None
            if terrain:
                mappable = _terrain(ax, d)
                v = float(d["voxel_m"])
                xs.append(np.array([0.0, d["occupied"].shape[1] * v]))
                ys.append(np.array([0.0, d["occupied"].shape[0] * v]))
            for role, color, label, ls in _roles(d):
                ned = d.get(f"{role}_ned_m")
                if ned is None or len(ned) == 0:
                    continue
                e, n, u = _enu(ned)
                ax.plot(e, n, u, color=color, lw=1.2, ls=ls, label=label, zorder=5)
                # Start as a large ring, end as a small square: a flight that lands where it took off shows both.
                ax.scatter(
                    [e[0]], [n[0]], [u[0]], facecolors="none", edgecolors=color, marker="o", s=60,
                    linewidths=1.2, zorder=6, depthshade=False,
                )  # fmt: skip
                ax.scatter(
                    [e[-1]], [n[-1]], [u[-1]], color=color, marker="s", s=14, edgecolors="k",
                    linewidths=0.5, zorder=7, depthshade=False,
                )  # fmt: skip
                xs.append(e)
                ys.append(n)
                zs.append(u)
            ax.scatter([], [], [], facecolors="none", edgecolors="grey", marker="o", s=60, label="start")
            ax.scatter([], [], [], color="grey", marker="s", s=14, edgecolors="k", label="end")
            _equal(ax, xs, ys, zs)
            _label_3d(ax)
            if title:
                ax.set_title(str(title))
            ax.legend(loc="upper left", ncol=2, frameon=False, bbox_to_anchor=(0.0, 1.02))
            if mappable is not None:
                fig.colorbar(mappable, ax=ax, shrink=0.55, pad=0.08, label="terrain and obstacle top (m)")
            written.append(save(fig, target))
    return written


def plot_coverage(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Measured volume against the world (3D measured voxels, top-view share, per-layer counts).

    Options used: terrain (bool), title (str, none by default), format (extension of default names).
    """
    import matplotlib as mpl
    import matplotlib.patheffects as pe
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    title = options.get("title")
    ext = default_ext(options)
    written: list[Path] = []
    for inp in inputs:
        d = _load(Path(inp))
        target = _target(Path(inp), out, "coverage", len(inputs) > 1, ext)
        occ = d["occupied"].astype(bool)
        meas = d["measured"].astype(bool) & ~occ
        free = ~occ
        v = float(d["voxel_m"])
        nx, ny, nz = occ.shape
        cov = meas.sum() / max(1, free.sum())
        # A campaign's sortie (fly --continue): the map is the whole campaign's; the voxels its earlier
        # sorties measured are drawn lighter than this sortie's.
        before = d["measured_before"].astype(bool) & meas if "measured_before" in d else None
        sortie = int(d["campaign_sortie"]) if "campaign_sortie" in d else 1
        top = _top_m(occ, v)
        terrain_norm = mpl.colors.Normalize(0.0, max(float(top.max()), v))
        with figure_style() as plt:
            fig = plt.figure(figsize=(PAGE_IN, PAGE_IN * 0.36))
            grid = fig.add_gridspec(1, 3, width_ratios=[1.0, 1.3, 0.75], wspace=0.55, left=0.0, right=1.0)
            ax3 = fig.add_subplot(grid[0], projection="3d")
            if options.get("terrain", True):
                _terrain(ax3, d, alpha=0.25)
            shown = [(meas if before is None else meas & ~before, MEASURED_COLOR, 1.0)]
            if before is not None:
                shown.insert(0, (before, MEASURED_COLOR, 0.25))
            for mask, color, alpha in shown:
                idx = np.argwhere(mask)
                if len(idx):
                    c = (idx + 0.5) * v
                    ax3.scatter(
                        c[:, 1], c[:, 0], c[:, 2], color=color, alpha=alpha, s=4, depthshade=False,
                        marker="s", lw=0,
                    )  # fmt: skip
            ax3.set_xlim(0, ny * v)
            ax3.set_ylim(0, nx * v)
            ax3.set_zlim(0, max(nx, ny) * v)
            ax3.set_box_aspect((1, 1, 1))
            _label_3d(ax3)
            head = f"(a) measured: {int(meas.sum())} of {int(free.sum())} free voxels ({cov * 100:.1f} %)"
            handles = [Line2D([], [], ls="", marker="s", color=MEASURED_COLOR, ms=4, label="measured voxel")]
            if before is not None:
                head = (
                    f"(a) campaign of {sortie} sorties: {int(meas.sum())} of\n"
                    f"{int(free.sum())} free voxels ({cov * 100:.1f} %)"
                )
                handles = [
                    Line2D([], [], ls="", marker="s", color=MEASURED_COLOR, alpha=0.25, ms=4, label="earlier sorties"),
                    Line2D([], [], ls="", marker="s", color=MEASURED_COLOR, ms=4,
                           label=f"this sortie (+{int((meas & ~before).sum())})"),
                ]  # fmt: skip
            ax3.set_title(head)
            ax3.legend(
                handles=[
                    *handles,
                    Patch(color=_terrain_cmap()(0.6), alpha=0.5, label="terrain and obstacles"),
                ],
                loc="upper center",
                frameon=False,
                ncol=2,
                bbox_to_anchor=(0.5, 1.0),
                handletextpad=0.3,
                columnspacing=0.8,
            )

            ax2 = fig.add_subplot(grid[1])
            share = meas.sum(axis=2) / np.maximum(free.sum(axis=2), 1)
            ext_m = (0, ny * v, 0, nx * v)
            grey = ax2.imshow(top, origin="lower", extent=ext_m, cmap="Greys", norm=terrain_norm, alpha=0.6)
            im = ax2.imshow(
                np.ma.masked_where(share <= 0, share),
                origin="lower",
                extent=ext_m,
                cmap="viridis",
                vmin=0,
                vmax=max(share.max(), 1e-3),
            )
            halo = [pe.Stroke(linewidth=2.6, foreground="white"), pe.Normal()]
            for role, color, label, ls in _roles(d):
                ned = d.get(f"{role}_ned_m")
                if ned is not None and len(ned):
                    e, n, _ = _enu(ned)
                    # Above the cells (zorder) with a white halo: visible on every viridis shade.
                    ax2.plot(e, n, color=color, lw=1.0, ls=ls, label=label, zorder=5, path_effects=halo)
            ax2.set_xlabel("east (m)")
            ax2.set_ylabel("north (m)")
            ax2.set_title("(b) top view, share of each column measured")
            ax2.legend(loc="upper right", frameon=True, framealpha=0.85)
            from mpl_toolkits.axes_grid1 import make_axes_locatable

            div = make_axes_locatable(ax2)
            fig.colorbar(im, cax=div.append_axes("right", size="4%", pad=0.06), label="share measured")
            fig.colorbar(grey, cax=div.append_axes("right", size="4%", pad=0.5), label="terrain top (m)")

            ax1 = fig.add_subplot(grid[2])
            layers = (np.arange(nz) + 0.5) * v
            ax1.barh(layers, free.sum(axis=(0, 1)), height=0.8 * v, color=FREE_COLOR, label="free voxels")
            if before is None:
                ax1.barh(
                    layers, meas.sum(axis=(0, 1)), height=0.8 * v, color=MEASURED_COLOR, label="measured"
                )
            else:
                nb = before.sum(axis=(0, 1))
                ax1.barh(
                    layers, nb, height=0.8 * v, color=MEASURED_COLOR, alpha=0.35, label="earlier sorties"
                )
                ax1.barh(
                    layers, (meas & ~before).sum(axis=(0, 1)), left=nb, height=0.8 * v, color=MEASURED_COLOR,
                    label="this sortie",
                )  # fmt: skip
            ax1.set_xlabel("voxels")
            ax1.set_ylabel("height of the layer (m)")
            ax1.set_title("(c) per height layer")
            ax1.legend(loc="lower right", frameon=True, framealpha=0.85)
            if title:
                fig.suptitle(str(title))
            written.append(save(fig, target))
    return written
