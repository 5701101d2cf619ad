"""`lfscan plot gas field.npz|RUN`: the reconstructed methane field in slices, the beams, the source.

Panels: (a) the terrain-following layer through the field's peak - in every column the voxel as
many layers above that column's ground as the peak is above its own (north up, east right), so a
ground-hugging plume stays in view over hills and hollows instead of a fixed altitude that is
underground on the hills and far above the low ground - with the beams flown within a voxel of that
height above the ground, (b) the vertical slice along east and (c) along north through
the peak, excess ppm on one colour scale; voxels no beam informs are left blank, terrain and
obstacles grey. When the field file carries the truth (`lfscan gas reconstruct --truth`), a second
row shows the true field in the same slices and scale, and the source is marked (a star).
A run folder: its field.npz, or else its beams.csv reconstructed on the run's world.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lfscan_cli.errors import ConfigError
from lfscan_cli.plots.style import LEADER_COLOR, PAGE_IN, check_format, default_ext, figure_style, save


def _field_of(inp: Path) -> dict[str, np.ndarray]:
    from lfscan_cli.gas.reconstruct import load_field

    if inp.is_dir():
        if (inp / "field.npz").is_file():
            return load_field(inp / "field.npz")
        if (inp / "beams.csv").is_file():
            import tempfile

            from lfscan_cli.gas.analysis import reconstruct_beams

            with tempfile.TemporaryDirectory() as td:
                reconstruct_beams(inp, out=Path(td) / "field.npz")
                return load_field(Path(td) / "field.npz")
        raise ConfigError(
            f"{inp} has no field.npz or beams.csv (run lfscan gas reconstruct, or fly with --gas)"
        )
    return load_field(inp)


def _target(inp: Path, out: Path | None, many: bool, ext: str) -> Path:
    folder = inp if inp.is_dir() else inp.parent
    stem = "gas" if inp.is_dir() else f"{inp.stem}_gas"
    if out is None:
        return folder / f"{stem}{ext}"
    if out.suffix:
        check_format(out)
        return out.with_name(f"{out.stem}_{inp.stem}{out.suffix}") if many else out
    return out / f"{stem}{ext}"


def plot_gas(inputs: list[Path], out: Path | None, **options: Any) -> list[Path]:
    """Slices of the reconstructed (and, when known, the true) field. Options used: title, format."""
    ext = default_ext(options)
    written = []
    for inp in inputs:
        d = _field_of(Path(inp))
        written.append(_draw(d, _target(Path(inp), out, len(inputs) > 1, ext), options.get("title")))
    return written


def _draw(d: dict[str, np.ndarray], target: Path, title: str | None) -> Path:
    import matplotlib as mpl

    field = d["excess_ppm"].astype(float)
    occ = d["occupied"].astype(bool)
    model_based = bool(d["model_based"]) if "model_based" in d else False
    support = d["support"].astype(bool) if "support" in d else d["observed"].astype(bool)
    if model_based:  # the fitted plume stands where no beam reaches: the field is defined everywhere
        support = ~d["occupied"].astype(bool)
    v = float(d["voxel_m"])
    nx, ny, nz = field.shape
    truth = d["true_excess_ppm"].astype(float) if "true_excess_ppm" in d else None
    pk = np.unravel_index(int(np.argmax(field)), field.shape)
    vmax = float(max(field.max(), truth[support].max() if truth is not None and support.any() else 0.0, 1e-6))
    norm = mpl.colors.PowerNorm(0.5, vmin=0.0, vmax=vmax)
    # The scale is the reconstruction's (and the truth's where beams reach), so the two rows compare;
    # truth beyond it (the plume's core where no beam flew) gets its own colour instead of
    # saturating to the scale's darkest, which read as the peak.
    over = truth is not None and float(truth[~occ].max()) > vmax * 1.0001
    cmap = mpl.colormaps["magma_r"].with_extremes(bad=(0.0, 0.0, 0.0, 0.0), over="#1f9e89")
    rows = 2 if truth is not None else 1
    with figure_style() as plt:
        fig, axes = plt.subplots(
            rows, 3, figsize=(PAGE_IN, PAGE_IN * (0.34 * rows + 0.02)), squeeze=False,
            gridspec_kw={"width_ratios": [ny, ny, nx], "wspace": 0.35, "hspace": 0.45},
        )  # fmt: skip
        for r in range(rows):
            f = field if r == 0 else truth
            mask = support if r == 0 else ~occ
            label = (
                ("reconstructed (model-based)" if model_based else "reconstructed")
                if r == 0
                else "true (time-averaged)"
            )
            _slices(axes[r], f, mask, occ, pk, v, norm, cmap, label)
        _beams(axes[0][0], d, int(pk[2] - ground_top(occ)[pk[0], pk[1]]), occ, v)
        if "sources_m" in d:
            for ax_row in axes:
                for s in np.atleast_2d(d["sources_m"]):
                    ax_row[0].plot(
                        s[1], s[0], marker="*", ms=9, color=LEADER_COLOR, mec="white", mew=0.6, ls=""
                    )
                    ax_row[1].plot(
                        s[1], s[2], marker="*", ms=9, color=LEADER_COLOR, mec="white", mew=0.6, ls=""
                    )
                    ax_row[2].plot(
                        s[0], s[2], marker="*", ms=9, color=LEADER_COLOR, mec="white", mew=0.6, ls=""
                    )
        sm = mpl.cm.ScalarMappable(norm=norm, cmap=cmap)
        cb = fig.colorbar(
            sm, ax=axes.ravel().tolist(), fraction=0.025, pad=0.02, extend="max" if over else "neither"
        )
        cb.set_label("excess CH$_4$ (ppm)")
        bg = float(d["background_ppm"]) if "background_ppm" in d else float("nan")
        if title:
            fig.suptitle(title)
        blank = "" if model_based else "blank: no beam informs the voxel; "
        note = f"background {bg:.3f} ppm (estimated); {blank}grey: terrain/obstacles"
        if over:
            note += f"; teal: true excess above the scale (up to {float(truth[~occ].max()):.2g} ppm where no beam flew)"
        fig.text(0.0, -0.02, note, fontsize=6.5, ha="left", va="top")
        return save(fig, target)


def ground_top(occ: np.ndarray) -> np.ndarray:
    """(X, Y) per column the index of its lowest voxel with free sky above (as World.ground_top_vox)."""
    z = occ.shape[2]
    top = z - np.argmax(occ[:, :, ::-1], axis=2)
    return np.where(occ.any(axis=2), top, 0).astype(np.int64)


def terrain_layer(a: np.ndarray, occ: np.ndarray, above: int) -> tuple[np.ndarray, np.ndarray]:
    """(values (X, Y), inside (X, Y)): per column the voxel `above` layers over its ground; `inside`
    is False where that is above the grid's top."""
    k = ground_top(occ) + above
    inside = k < a.shape[2]
    kk = np.minimum(k, a.shape[2] - 1)
    vals = np.take_along_axis(a, kk[:, :, None], axis=2)[:, :, 0]
    return vals, inside


def _slices(axs, f, mask, occ, pk, v, norm, cmap, label) -> None:
    nx, ny, nz = f.shape
    n0, e0, u0 = pk
    above = int(u0 - ground_top(occ)[n0, e0])
    grey = np.array([0.55, 0.55, 0.55, 1.0])

    def show(ax, img, occ2d, extent, xl, yl, ttl):
        data = np.ma.masked_where(~img[1], img[0])
        ax.set_facecolor("white")
        o = np.zeros((*occ2d.shape, 4))
        o[occ2d] = grey
        ax.imshow(
            data, origin="lower", extent=extent, cmap=cmap, norm=norm, interpolation="nearest", aspect="equal"
        )
        ax.imshow(o, origin="lower", extent=extent, interpolation="nearest", aspect="equal")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(ttl)

    fl, inside = terrain_layer(f, occ, above)
    ml, _ = terrain_layer(mask, occ, above)
    show(axs[0], (fl, ml & inside), ~inside, (0, ny * v, 0, nx * v), "east (m)", "north (m)",
         f"({'a' if label.startswith('r') else 'd'}) {label}, {above * v:.0f}-{(above + 1) * v:.0f} m "
         "above ground")  # fmt: skip
    show(axs[1], (f[n0, :, :].T, mask[n0, :, :].T), occ[n0, :, :].T, (0, ny * v, 0, nz * v), "east (m)", "up (m)",
         f"({'b' if label.startswith('r') else 'e'}) north {n0 * v:.0f}-{(n0 + 1) * v:.0f} m")  # fmt: skip
    show(axs[2], (f[:, e0, :].T, mask[:, e0, :].T), occ[:, e0, :].T, (0, nx * v, 0, nz * v), "north (m)", "up (m)",
         f"({'c' if label.startswith('r') else 'f'}) east {e0 * v:.0f}-{(e0 + 1) * v:.0f} m")  # fmt: skip


def _beams(ax, d, above: int, occ: np.ndarray, v: float) -> None:
    if "beams_leader_m" not in d:
        return
    a = d["beams_leader_m"].astype(float)
    b = d["beams_follower_m"].astype(float)
    mid = 0.5 * (a + b)
    i = np.clip((mid[:, 0] // v).astype(np.int64), 0, occ.shape[0] - 1)
    j = np.clip((mid[:, 1] // v).astype(np.int64), 0, occ.shape[1] - 1)
    agl = mid[:, 2] - ground_top(occ)[i, j] * v  # the beam's height above the ground under it
    near = np.abs(agl - (above + 0.5) * v) <= v
    if not near.any():
        return
    from matplotlib.collections import LineCollection

    segs = np.stack([a[near][:, [1, 0]], b[near][:, [1, 0]]], axis=1)
    step = max(1, len(segs) // 600)  # a readable sample of a dense campaign
    ax.add_collection(LineCollection(segs[::step], colors="#0072B2", linewidths=0.25, alpha=0.18))
    ax.plot([], [], color="#0072B2", lw=0.6, label=f"beams within 1 voxel ({int(near.sum())})")
    ax.legend(loc="upper left", frameon=False, fontsize=6, bbox_to_anchor=(0.0, -0.22), borderaxespad=0)
