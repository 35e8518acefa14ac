"""Headless pictures of face meshes (matplotlib's Agg canvas; no display, no GPU, no pyplot state).

The view is a front view that reads as a face: orthographic projection onto the x–y plane (+z towards
the viewer), triangles drawn back to front by their mean depth (painter's algorithm) in one
``PolyCollection``, each shaded by Lambert's law from its face normal. Triangles facing away are
skipped. About a second for a few panels of a 10K-triangle face.

- :func:`render_error_maps`: the paper's Figure 5, per-vertex error against the truth for a few shapes
  and methods, one shared colour scale with a colour bar in cm.
- :func:`render_regions`: the paper's Figure 3, one panel per segmentation level, triangles coloured
  by region id.

PNGs are written atomically (a temporary file in the same folder, then ``os.replace``), with the
usual mode (``0666 & ~umask``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from .errors import InputError
from .files import write_atomic

__all__ = ["render_error_maps", "render_regions"]

_LIGHT = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0])
_AMBIENT = 0.35
_GREY = np.array([0.82, 0.80, 0.78])
_BACKGROUND = "white"


def _shade(verts, triangles):
    """Per-triangle Lambert intensity (T,) in [ambient, 1], front-facing mask (T,), depth (T,)."""
    p = verts[triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1)
    n = n / np.where(norm > 0.0, norm, 1.0)[:, None]
    lambert = np.clip(n @ _LIGHT, 0.0, 1.0)
    return _AMBIENT + (1.0 - _AMBIENT) * lambert, n[:, 2] > 0.0, p[:, :, 2].mean(axis=1)


def _draw_mesh(ax, verts, triangles, rgb, limits):
    """Draw one mesh. verts: (V,3); triangles: (T,3); rgb: (T,3) base colours; limits: (xmin, xmax, ymin, ymax)."""
    verts = np.asarray(verts, dtype=np.float64)
    triangles = np.asarray(triangles)
    light, front, depth = _shade(verts, triangles)
    keep = np.nonzero(front)[0]
    keep = keep[np.argsort(depth[keep], kind="stable")]
    colours = np.clip(rgb[keep] * light[keep, None], 0.0, 1.0)
    polys = verts[triangles[keep]][:, :, :2]
    # Edges in the face colour close the hairline gaps antialiasing would leave between triangles.
    ax.add_collection(
        PolyCollection(polys, facecolors=colours, edgecolors=colours, linewidths=0.25, antialiaseds=False)
    )
    ax.set_xlim(limits[0], limits[1])
    ax.set_ylim(limits[2], limits[3])
    ax.set_aspect("equal")
    ax.set_axis_off()


def _limits(meshes, margin=0.03):
    """A common (xmin, xmax, ymin, ymax) for meshes (…,V,3) in the front view."""
    lo = np.min([np.asarray(m)[..., :2].reshape(-1, 2).min(axis=0) for m in meshes], axis=0)
    hi = np.max([np.asarray(m)[..., :2].reshape(-1, 2).max(axis=0) for m in meshes], axis=0)
    pad = margin * (hi - lo).max()
    return lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(path, FigureCanvasAgg(fig).print_png)


def _scale_tops(vmax, errors: Mapping[str, np.ndarray], k: int) -> list[float]:
    """The top of the colour scale of each of the ``k`` rows: ``vmax`` (one, or one per row), else
    the largest error shown (at least 1e-6)."""
    if vmax is None:
        return [max([float(e.max()) for e in errors.values()] + [1e-6])] * k
    if np.ndim(vmax) == 0:
        return [float(vmax)] * k
    if len(vmax) != k:
        raise ValueError(f"{len(vmax)} colour scale tops (vmax) for {k} shapes")
    return [max(float(v), 1e-12) for v in vmax]


def _colour_bar(fig, cell, norm, cm, label: str, fontsize: int) -> None:
    cax = fig.add_subplot(cell)
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap=cm), cax=cax)
    bar.set_label(label, fontsize=fontsize)
    bar.ax.tick_params(labelsize=fontsize - 1)


def _checked_predictions(truth, predictions: Mapping[str, np.ndarray], row_titles):
    """Truth and predictions as float64 ``(K, V, 3)`` (one shape ``(V, 3)`` becomes ``K = 1``)."""
    truth = np.asarray(truth, dtype=np.float64)
    truth = truth[None] if truth.ndim == 2 else truth
    preds = {}
    for name, p in predictions.items():
        p = np.asarray(p, dtype=np.float64)
        p = p[None] if p.ndim == 2 else p
        if p.shape != truth.shape:
            raise InputError(f"prediction {name!r} has shape {p.shape}, truth {truth.shape}")
        preds[name] = p
    if row_titles is not None and len(row_titles) != truth.shape[0]:
        raise InputError(f"{len(row_titles)} row titles for {truth.shape[0]} shapes")
    return truth, preds


def render_error_maps(
    path,
    triangles,
    truth,
    predictions: Mapping[str, np.ndarray],
    *,
    row_titles: Sequence[str] | None = None,
    vmax: float | Sequence[float] | None = None,
    title: str | None = None,
    bar_label: str = "vertex error (cm)",
    cmap: str = "YlOrRd",
    panel_inches: float = 2.4,
    dpi: int = 110,
) -> Path:
    """Error maps like the paper's Figure 5: rows are shapes, columns the methods, then the truth.

    Each method's panel shows its mesh coloured by per-vertex error ``‖prediction − truth‖`` (cm),
    averaged over each triangle's vertices and Lambert-shaded, with the shape's RMSE in the title; all
    panels share one colour scale (0 to ``vmax``) and one colour bar labelled ``bar_label``, or, with
    one ``vmax`` per row, each row has its own scale and colour bar (errors above the top of a scale
    get its top colour). The last column shows the truth, shaded grey.

    Args:
        path: the PNG to write (atomically; parent folders are created).
        triangles: shape ``(T, 3)`` int, counter-clockwise seen from the front.
        truth: shape ``(K, V, 3)`` (or ``(V, 3)`` for one shape), the ground truth.
        predictions: method name -> shape ``(K, V, 3)`` (or ``(V, 3)``), e.g. ``{"DT": rough, "CT": out}``.
        row_titles: K labels, e.g. expression names.
        vmax: top of the colour scale in cm, or K tops (one scale per row); default the largest
            vertex error shown (at least 1e-6).
        title: a line above the figure (e.g. which method variant it shows).
        bar_label: the colour bar's label.
        cmap: a matplotlib colormap name.
        panel_inches: width of one panel.
        dpi: resolution.
    Returns:
        The path written.
    """
    tris = np.asarray(triangles)
    truth, preds = _checked_predictions(truth, predictions, row_titles)
    k = truth.shape[0]
    errors = {name: np.linalg.norm(p - truth, axis=-1) for name, p in preds.items()}  # (K, V) each
    tops = _scale_tops(vmax, errors, k)
    per_row = np.ndim(vmax) == 1
    cm = colormaps[cmap]

    ncol = len(preds) + 1
    limits = _limits([truth, *preds.values()])
    aspect = (limits[3] - limits[2]) / (limits[1] - limits[0])
    head = 0.3 if title else 0.0
    fig = Figure(figsize=(panel_inches * ncol + 0.9 + 0.3 * per_row, panel_inches * aspect * k + 0.5 + head), dpi=dpi)
    fig.patch.set_facecolor(_BACKGROUND)
    top = 0.95 - head / fig.get_figheight()
    right = 1.0 - (0.6 if per_row else 0.65) / fig.get_figwidth()  # room for the bar's ticks and label
    grid = fig.add_gridspec(k, ncol + 1, width_ratios=[1.0] * ncol + [0.06], wspace=0.04, hspace=0.12,
                            left=0.06 if row_titles is not None else 0.01, right=right,
                            top=top, bottom=0.02)  # fmt: skip
    if title:
        fig.suptitle(title, fontsize=9, y=0.995)
    for i in range(k):
        norm = Normalize(0.0, tops[i])
        for j, name in enumerate(preds):
            ax = fig.add_subplot(grid[i, j])
            tri_err = errors[name][i][tris].mean(axis=1)
            _draw_mesh(ax, preds[name][i], tris, cm(norm(tri_err))[:, :3], limits)
            rmse = float(np.sqrt(np.mean(errors[name][i] ** 2)))
            ax.set_title(f"{name}  RMSE {rmse:.3f} cm", fontsize=8)
        ax = fig.add_subplot(grid[i, ncol - 1])
        _draw_mesh(ax, truth[i], tris, np.broadcast_to(_GREY, (len(tris), 3)), limits)
        ax.set_title("truth", fontsize=8)
        if row_titles is not None:
            fig.text(0.005, top - (i + 0.5) / k * (top - 0.02), row_titles[i], rotation=90,
                     va="center", ha="left", fontsize=8)  # fmt: skip
        if per_row:
            _colour_bar(fig, grid[i, ncol], norm, cm, bar_label, fontsize=6)
    if not per_row:
        _colour_bar(fig, grid[:, ncol], Normalize(0.0, tops[0]), cm, bar_label, fontsize=8)
    return _save(fig, path)


def render_regions(
    path,
    rest,
    triangles,
    regions_per_level: Sequence[np.ndarray],
    *,
    titles: Sequence[str] | None = None,
    cmap: str = "tab20",
    panel_inches: float = 2.6,
    dpi: int = 110,
) -> Path:
    """Region maps like the paper's Figure 3: one front-view panel per segmentation level.

    Args:
        path: the PNG to write (atomically).
        rest: shape ``(V, 3)``, the mesh to draw.
        triangles: shape ``(T, 3)`` int.
        regions_per_level: one ``(T,)`` int array of region ids per panel (e.g. tree levels 1..4).
        titles: one title per panel; default ``"level l: R regions"``.
        cmap: a qualitative matplotlib colormap; ids cycle through its colours (neighbouring ids differ).
        panel_inches: width of one panel.
        dpi: resolution.
    Returns:
        The path written.
    """
    rest = np.asarray(rest, dtype=np.float64)
    tris = np.asarray(triangles)
    levels = [np.asarray(r) for r in regions_per_level]
    for r in levels:
        if r.shape != (len(tris),):
            raise InputError(f"regions of shape {r.shape}, expected ({len(tris)},)")
    if titles is not None and len(titles) != len(levels):
        raise InputError(f"{len(titles)} titles for {len(levels)} levels")
    cm = colormaps[cmap]
    # A listed (qualitative) colormap: index its colours; a continuous one: sample 20 colours.
    palette = np.asarray(getattr(cm, "colors", cm(np.linspace(0.0, 1.0, 20))))[:, :3]
    limits = _limits([rest])
    aspect = (limits[3] - limits[2]) / (limits[1] - limits[0])
    n = len(levels)
    fig = Figure(figsize=(panel_inches * n, panel_inches * aspect + 0.4), dpi=dpi)
    fig.patch.set_facecolor(_BACKGROUND)
    for i, r in enumerate(levels):
        ax = fig.add_subplot(1, n, i + 1)
        _, ids = np.unique(r, return_inverse=True)
        rgb = palette[ids.ravel() % len(palette)]
        _draw_mesh(ax, rest, tris, rgb, limits)
        title = titles[i] if titles is not None else f"level {i + 1}: {ids.max() + 1} regions"
        ax.set_title(title, fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, top=0.92, bottom=0.01, wspace=0.03)
    return _save(fig, path)
