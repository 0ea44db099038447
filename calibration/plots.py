"""Figures of the region model: region maps and the error-against-k curve.

A *region map* draws one row of C (one selected marker's coefficients over
all n markers) on the frontal face: the x, y of the rest positions (x toward
the subject's left appears on the viewer's right, as when facing the
subject). Values are interpolated over the Delaunay triangulation of the
markers, whose outline is the face outline, and shown red for positive and
blue for negative weights on a scale symmetric about zero, as in Lucero &
Munhall's Figs. 2-3. The selected marker is drawn as a large star, the other
selected markers as open circles, the rest as dots.

Only the non-interactive Agg backend is used, so this works headless and
never opens a window. matplotlib is imported inside the functions to keep
``import calibration.plots`` cheap.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.atomic_file import atomic_path
from numpy.typing import NDArray

__all__ = ["plot_region_map", "plot_error_curve", "plot_selection_map"]

FloatArray = NDArray[np.float64]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: Path, dpi: int) -> None:
    """Save a PNG atomically: a reader never sees a half-written image."""
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")


def plot_region_map(
    path: str | Path,
    positions_mm: FloatArray,
    weights: FloatArray,
    *,
    selected_index: int,
    other_selected: Sequence[int] = (),
    labels: Sequence[str] | None = None,
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Write a PNG of one independent region.

    Parameters
    ----------
    path : str or Path
        Output PNG.
    positions_mm : ndarray, shape (n, 3)
        Rest positions (mm, head coordinates); x and y are drawn.
    weights : ndarray, shape (n,)
        The region's coefficient at each marker (1 at the selected marker).
    selected_index : int
        Column of the marker this region belongs to.
    other_selected : sequence of int
        The other selected markers, drawn as open circles.
    labels : sequence of str, optional
        Marker labels written beside the dots (e.g. layout ids).
    """
    import matplotlib.tri as mtri
    from matplotlib.colors import TwoSlopeNorm

    plt = _pyplot()
    pos = np.asarray(positions_mm, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    x, y = pos[:, 0], pos[:, 1]
    tri = mtri.Triangulation(x, y)
    vmax = float(np.max(np.abs(w))) or 1.0
    norm = TwoSlopeNorm(vmin=-vmax, vcenter=0.0, vmax=vmax)
    fig, ax = plt.subplots(figsize=(5.0, 5.6))
    try:
        refiner = mtri.UniformTriRefiner(tri)
        fine, w_fine = refiner.refine_field(w, subdiv=3)
        levels = np.linspace(-vmax, vmax, 25)
        cs = ax.tricontourf(fine, w_fine, levels=levels, cmap="bwr", norm=norm, extend="both")
        ax.tricontour(fine, w_fine, levels=[0.0], colors="k", linewidths=0.4, alpha=0.5)
        # The convex hull of the markers is the face outline.
        from scipy.spatial import ConvexHull

        for a, b in ConvexHull(np.column_stack([x, y])).simplices:
            ax.plot(x[[a, b]], y[[a, b]], color="0.3", lw=0.8)
        ax.scatter(x, y, s=9, c="k", zorder=3)
        others = [i for i in other_selected if i != selected_index]
        if others:
            ax.scatter(x[others], y[others], s=60, facecolors="none", edgecolors="k", zorder=4)
        ax.scatter(
            [x[selected_index]], [y[selected_index]], s=260, marker="*", c="gold",
            edgecolors="k", linewidths=1.0, zorder=5,
        )
        if labels is not None:
            for xi, yi, lab in zip(x, y, labels, strict=False):
                ax.annotate(lab, (xi, yi), xytext=(2, 2), textcoords="offset points", fontsize=5)
        fig.colorbar(cs, ax=ax, shrink=0.7, label="coefficient")
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm, subject's left →)")
        ax.set_ylabel("y (mm)")
        ax.set_title(title, fontsize=9)
        out = Path(path)
        _save(fig, out, dpi)
    finally:
        plt.close(fig)
    return out


def plot_error_curve(
    path: str | Path,
    curve: Sequence[dict[str, Any]],
    *,
    chosen_k: int | None = None,
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Write a PNG of RMS error (train, held-out) and σ_k against k.

    Parameters
    ----------
    curve : sequence of dict
        Entries with ``k``, ``train_rms_mm``, ``heldout_rms_mm`` (may be
        None) and ``sigma_k``, as in ``KinematicRegions.metrics()["k_curve"]``.
    chosen_k : int, optional
        Marked with a vertical line.
    """
    plt = _pyplot()
    ks = [int(c["k"]) for c in curve]
    tr = [float(c["train_rms_mm"]) for c in curve]
    ho = [np.nan if c.get("heldout_rms_mm") is None else float(c["heldout_rms_mm"]) for c in curve]
    sig = [float(c["sigma_k"]) for c in curve]
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    try:
        ax.plot(ks, tr, "o-", label="train RMS (mm)")
        if not np.all(np.isnan(ho)):
            ax.plot(ks, ho, "s-", label="held-out RMS (mm)")
        ax.set_xlabel("k (selected markers)")
        ax.set_ylabel("RMS reconstruction error (mm)")
        ax.set_yscale("log")
        ax2 = ax.twinx()
        ax2.plot(ks, sig, "^--", color="0.5", label="σ_k")
        ax2.set_ylabel("σ_k (mm)")
        if chosen_k is not None:
            ax.axvline(chosen_k, color="k", ls=":", lw=1)
        lines = ax.get_legend_handles_labels()
        lines2 = ax2.get_legend_handles_labels()
        ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        out = Path(path)
        _save(fig, out, dpi)
    finally:
        plt.close(fig)
    return out


def plot_selection_map(
    path: str | Path,
    positions_mm: FloatArray,
    selections: dict[str, Sequence[int]],
    *,
    labels: Sequence[str] | None = None,
    title: str = "",
    dpi: int = 110,
) -> Path:
    """Write a PNG marking several selections on the face (e.g. session a vs b).

    Parameters
    ----------
    selections : dict of str to sequence of int
        Label -> selected column indices, in order; the order is written
        next to each mark.
    """
    plt = _pyplot()
    pos = np.asarray(positions_mm, dtype=np.float64)
    x, y = pos[:, 0], pos[:, 1]
    fig, ax = plt.subplots(figsize=(5.0, 5.6))
    markers = ["o", "s", "^", "D"]
    sizes = [160, 70, 50, 40]
    try:
        ax.scatter(x, y, s=9, c="0.6", zorder=2)
        for m, (name, sel) in enumerate(selections.items()):
            sel = list(sel)
            ax.scatter(
                x[sel], y[sel], s=sizes[m % 4], marker=markers[m % 4], facecolors="none",
                edgecolors=f"C{m}", linewidths=1.4, label=name, zorder=3,
            )
            for order, i in enumerate(sel, start=1):
                ax.annotate(str(order), (x[i], y[i]), xytext=(4, -8 - 7 * m),
                            textcoords="offset points", fontsize=6, color=f"C{m}")
        if labels is not None:
            for xi, yi, lab in zip(x, y, labels, strict=False):
                ax.annotate(lab, (xi, yi), xytext=(2, 2), textcoords="offset points", fontsize=5)
        ax.set_aspect("equal")
        ax.legend(fontsize=8, loc="upper right")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        out = Path(path)
        _save(fig, out, dpi)
    finally:
        plt.close(fig)
    return out
