"""Flight figures from a run folder's coverage.npz: the pair's 3D trajectories and the coverage.

`plot_trajectory`: 3D paths (leader blue, follower orange) in local metres from the world origin
(east, north, up), start (circle) and end (square) marked, equal axes, the terrain and obstacle top
surface optional. `plot_coverage`: the measured volume against the world: the measured voxels in 3D
over the terrain, per column the share of free voxels measured (top view, with the leader's path),
and per height layer free against measured voxels.

Inputs: run folders (or coverage.npz files). Output: `out` None -> into the run folder
(trajectory.png / coverage.png); a folder -> into it; a file -> that file (PNG, SVG, PDF); with
several inputs and a file, the run folder's name is added to the stem.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import ConfigError

LEADER_COLOR = "#1f77b4"
FOLLOWER_COLOR = "#ff7f0e"
FORMATS = (".png", ".svg", ".pdf")


def _load(p: Path) -> dict[str, np.ndarray]:
    f = p / "coverage.npz" if p.is_dir() else p
    if not f.exists():
        raise ConfigError(f"{p} has no coverage.npz (is it a flight run folder?)")
    try:
        with np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ConfigError(f"cannot read {f}: {e}") from None


def _target(inp: Path, out: Path | None, name: str, many: bool) -> Path:
    folder = inp if inp.is_dir() else inp.parent
    if out is None:
        return folder / f"{name}.png"
    if out.suffix:
        if out.suffix.lower() not in FORMATS:
            raise ConfigError(f"unsupported figure format {out.suffix!r} (use {', '.join(FORMATS)})")
        return out.with_name(f"{out.stem}_{folder.name}{out.suffix}") if many else out
    return out / (f"{name}_{folder.name}.png" if many else f"{name}.png")


def _enu(ned: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(east, north, up) metres from (north, east, down)."""
    ned = np.asarray(ned, dtype=np.float64).reshape(-1, 3)
    return ned[:, 1], ned[:, 0], -ned[:, 2]


def _terrain(ax: Any, d: dict[str, np.ndarray], alpha: float = 0.3) -> None:
    occ = d["occupied"].astype(bool)
    v = float(d["voxel_m"])
    z = occ.shape[2]
    any_occ = occ.any(axis=2)
    top = np.where(any_occ, z - np.argmax(occ[:, :, ::-1], axis=2), 0) * v
    nn, ee = np.meshgrid(
        (np.arange(occ.shape[0]) + 0.5) * v, (np.arange(occ.shape[1]) + 0.5) * v, indexing="ij"
    )
    ax.plot_surface(
        ee,
        nn,
        top,
        cmap="terrain",
        alpha=alpha,
        linewidth=0,
        antialiased=False,
        rstride=1,
        cstride=1,
        zorder=0,
    )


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


def plot_trajectory(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """3D trajectories of leader (blue) and follower (orange); returns the files written.

    Options used: terrain (bool, default True): draw the terrain and obstacle top surface.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terrain = bool(options.get("terrain", True))
    written: list[Path] = []
    for inp in inputs:
        d = _load(Path(inp))
        fig = plt.figure(figsize=(8, 7))
        ax = fig.add_subplot(projection="3d")
        # Draw in call order (terrain, then paths): mplot3d's depth sort would hide paths under the surface.
        ax.computed_zorder = False
        xs, ys, zs = [], [], []
        if terrain:
            _terrain(ax, d)
            v = float(d["voxel_m"])
            xs.append(np.array([0.0, d["occupied"].shape[1] * v]))
            ys.append(np.array([0.0, d["occupied"].shape[0] * v]))
        for role, color in (("leader", LEADER_COLOR), ("follower", FOLLOWER_COLOR)):
            ned = d.get(f"{role}_ned_m")
            if ned is None or len(ned) == 0:
                continue
            e, n, u = _enu(ned)
            ax.plot(e, n, u, color=color, lw=1.6, label=role, zorder=5)
            # Start as a large ring, end as a small square: a flight that lands where it took off shows both.
            ax.scatter(
                [e[0]],
                [n[0]],
                [u[0]],
                facecolors="none",
                edgecolors=color,
                marker="o",
                s=160,
                linewidths=2,
                zorder=6,
            )
            ax.scatter([e[-1]], [n[-1]], [u[-1]], color=color, marker="s", s=30, edgecolors="k", zorder=7)
            xs.append(e)
            ys.append(n)
            zs.append(u)
        ax.scatter(
            [], [], [], facecolors="none", edgecolors="grey", marker="o", s=160, linewidths=2, label="start"
        )
        ax.scatter([], [], [], color="grey", marker="s", s=30, edgecolors="k", label="end")
        _equal(ax, xs, ys, zs)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_zlabel("up (m)")
        cov = float(d.get("coverage", np.nan))
        ax.set_title(f"{Path(inp).name}: trajectories (coverage {cov * 100:.1f} %)")
        ax.legend(loc="upper left")
        target = _target(Path(inp), out, "trajectory", len(inputs) > 1)
        target.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(target, dpi=120)
        plt.close(fig)
        written.append(target)
    return written


def plot_coverage(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Measured volume against the world (3D measured voxels, top-view share, per-layer counts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    for inp in inputs:
        d = _load(Path(inp))
        occ = d["occupied"].astype(bool)
        meas = d["measured"].astype(bool) & ~occ
        free = ~occ
        v = float(d["voxel_m"])
        nx, ny, nz = occ.shape
        cov = meas.sum() / max(1, free.sum())
        fig = plt.figure(figsize=(15, 5))
        ax3 = fig.add_subplot(1, 3, 1, projection="3d")
        if options.get("terrain", True):
            _terrain(ax3, d, alpha=0.25)
        idx = np.argwhere(meas)
        if len(idx):
            c = (idx + 0.5) * v
            ax3.scatter(
                c[:, 1], c[:, 0], c[:, 2], c=c[:, 2], cmap="viridis", s=12, depthshade=False, label="measured"
            )
        ax3.set_xlim(0, ny * v)
        ax3.set_ylim(0, nx * v)
        ax3.set_zlim(0, max(nx, ny) * v)
        ax3.set_box_aspect((1, 1, 1))
        ax3.set_xlabel("east (m)")
        ax3.set_ylabel("north (m)")
        ax3.set_zlabel("up (m)")
        ax3.set_title(f"measured voxels: {int(meas.sum())} of {int(free.sum())} free ({cov * 100:.1f} %)")

        ax2 = fig.add_subplot(1, 3, 2)
        share = meas.sum(axis=2) / np.maximum(free.sum(axis=2), 1)
        top = np.where(occ.any(axis=2), nz - np.argmax(occ[:, :, ::-1], axis=2), 0) * v
        ext = (0, ny * v, 0, nx * v)
        ax2.imshow(top, origin="lower", extent=ext, cmap="Greys", alpha=0.6)
        im = ax2.imshow(
            np.ma.masked_where(share <= 0, share),
            origin="lower",
            extent=ext,
            cmap="viridis",
            vmin=0,
            vmax=max(share.max(), 1e-3),
        )
        fig.colorbar(im, ax=ax2, label="share of the column's free voxels measured")
        for role, color in (("leader", LEADER_COLOR), ("follower", FOLLOWER_COLOR)):
            ned = d.get(f"{role}_ned_m")
            if ned is not None and len(ned):
                e, n, _ = _enu(ned)
                ax2.plot(e, n, color=color, lw=1.0, label=role)
        ax2.set_xlabel("east (m)")
        ax2.set_ylabel("north (m)")
        ax2.set_title("top view (grey: terrain height)")
        ax2.legend(loc="upper right", fontsize=8)

        ax1 = fig.add_subplot(1, 3, 3)
        layers = (np.arange(nz) + 0.5) * v
        ax1.barh(layers, free.sum(axis=(0, 1)), height=0.8 * v, color="#cccccc", label="free voxels")
        ax1.barh(layers, meas.sum(axis=(0, 1)), height=0.8 * v, color="#2ca02c", label="measured")
        ax1.set_xlabel("voxels")
        ax1.set_ylabel("height of the layer (m)")
        ax1.set_title("per height layer")
        ax1.legend(loc="lower right", fontsize=8)
        fig.suptitle(f"{Path(inp).name}: coverage {cov * 100:.1f} % of the world's free volume")
        target = _target(Path(inp), out, "coverage", len(inputs) > 1)
        target.parent.mkdir(parents=True, exist_ok=True)
        fig.tight_layout()
        fig.savefig(target, dpi=110)
        plt.close(fig)
        written.append(target)
    return written
