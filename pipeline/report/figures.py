"""The run report's images, each rendered to PNG bytes: charts and maps with matplotlib (its
object API on the Agg canvas: no pyplot, so no global backend or figure state is touched) and
downsized copies of preview PNGs with Pillow.

Maps wider than the report shows are subsampled by striding before they are drawn, so the cost
of a figure does not grow with the raster it shows.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from pipeline.report.inputs import TaskRecord, WorkerUse

PREVIEW_WIDTH_PX = 512
"""Depth and probability maps are subsampled to at most this width."""
MAP_WIDTH_PX = 1024
"""Coverage maps are subsampled to at most this many cells along their longer side."""
DPI = 100


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def subsample(array: np.ndarray, max_size: int) -> np.ndarray:
    """Every k-th row and column of a (H, W) array, k the smallest step that brings its longer
    side to ``max_size`` or below (works on memory-mapped arrays without reading them whole)."""
    step = max(1, math.ceil(max(array.shape[:2]) / max_size))
    return np.asarray(array[::step, ::step])


def kept_share_chart(shares: np.ndarray, labels: Sequence[str] | None = None) -> bytes:
    """Bar chart of the share of pixels the filter kept, one bar per view (in %), the views'
    ``labels`` under the bars when there are at most 40 (else none are needed). Past 200 views
    the bars are drawn as one filled step outline (the same picture, without an artist per bar:
    a thousand bars took over a second to draw)."""
    n = len(shares)
    fig = Figure(figsize=(min(14.0, max(6.0, 0.25 * n + 2)), 3.2), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(n)
    if n < 200:
        ax.bar(x, 100 * shares, width=0.8, color="#3b75af", linewidth=0)
    else:
        ax.stairs(100 * shares, np.arange(n + 1) - 0.5, fill=True, color="#3b75af",
                  linewidth=0)
    ax.axhline(100 * float(np.median(shares)), color="#d62728", linewidth=1, linestyle="--",
               label="median")
    ax.set_ylabel("pixels kept (%)")
    ax.set_ylim(0, max(1.0, 105 * float(shares.max())))
    ax.set_xlim(-0.6, n - 0.4)
    if n <= 40 and labels is not None:
        ax.set_xticks(x, labels, rotation=60, ha="right", fontsize=7)
    else:
        ax.set_xlabel("view (in index order)")
        ax.set_xticks([])
    ax.legend(loc="upper right", fontsize=8)
    return _png(fig)


def depth_prob_preview(depth: np.ndarray, prob: np.ndarray, title: str) -> bytes:
    """Depth (colour map and bar, invalid pixels white) beside probability (gray, 0 to 1).

    The panels are placed at fixed offsets in inches (no layout solver: a report draws one per
    previewed view, and constrained layout took most of a preview's time)."""
    depth = subsample(depth, PREVIEW_WIDTH_PX).astype(np.float64)
    prob = subsample(prob, PREVIEW_WIDTH_PX)
    valid = np.isfinite(depth) & (depth > 0)
    shown = np.ma.masked_array(depth, mask=~valid)
    lo, hi = (np.percentile(depth[valid], [2, 98]) if valid.any() else (0.0, 1.0))
    if hi <= lo:
        hi = lo + 1e-6
    h, w = depth.shape
    panel_w = min(max(w / DPI, 3.0), PREVIEW_WIDTH_PX / DPI)   # small maps drawn larger
    panel_h = panel_w * h / w
    margin, title_h, bar_w, bar_gap, bar_labels = 0.1, 0.3, 0.12, 0.06, 0.75  # inches
    fig_w = 2 * (panel_w + bar_gap + bar_w + bar_labels) + 2 * margin
    fig_h = panel_h + title_h + 2 * margin
    fig = Figure(figsize=(fig_w, fig_h))
    cmap = _colormap("viridis").with_extremes(bad="white")
    panels = ((shown, cmap, lo, hi, "depth", "depth (m)"),
              (prob, "gray", 0.0, 1.0, "probability", "probability"))
    x = margin
    for data, colours, vmin, vmax, name, label in panels:
        ax = fig.add_axes((x / fig_w, margin / fig_h, panel_w / fig_w, panel_h / fig_h))
        im = ax.imshow(data, cmap=colours, vmin=vmin, vmax=vmax, interpolation="nearest",
                       aspect="auto")
        ax.set_title(f"{title}: {name}", fontsize=9)
        ax.set_axis_off()
        bar = fig.add_axes(((x + panel_w + bar_gap) / fig_w, margin / fig_h, bar_w / fig_w,
                            panel_h / fig_h))
        fig.colorbar(im, cax=bar, label=label)
        bar.tick_params(labelsize=8)
        x += panel_w + bar_gap + bar_w + bar_labels
    return _png(fig)


def coverage_map(coverage: np.ndarray, max_views: int) -> bytes:
    """Views per orthophoto cell with a colour bar up to ``max_views`` (the raster's maximum,
    which its subsampled copy may miss); cells no view sees in light gray."""
    shown = subsample(coverage, MAP_WIDTH_PX)
    top = max(1, int(max_views))
    h, w = shown.shape
    scale = min(7.0 / max(w, 1), 6.0 / max(h, 1))
    fig = Figure(figsize=(max(3.0, w * scale) + 1.5, max(2.0, h * scale) + 0.6),
                 layout="constrained")
    ax = fig.add_subplot()
    cmap = _colormap("viridis", top).with_extremes(under="#d9d9d9")
    im = ax.imshow(shown, cmap=cmap, vmin=0.5, vmax=top + 0.5, interpolation="nearest")
    ticks = np.unique(np.linspace(1, top, min(top, 8)).round().astype(int))
    fig.colorbar(im, ax=ax, ticks=ticks, extend="min", label="views seeing the cell (gray: none)")
    ax.set_axis_off()
    return _png(fig)


def worker_gantt(records: Sequence[TaskRecord], use: Sequence[WorkerUse],
                 stages: Sequence[str]) -> bytes:
    """One lane per worker with a bar per task, coloured by stage; lanes labelled with the
    worker's busy share; time in seconds since the first task started."""
    t0 = min(r.started for r in records)
    lanes = {u.worker: i for i, u in enumerate(use)}
    colours = {s: _colormap("tab10" if len(stages) <= 10 else "tab20")(i % 20)
               for i, s in enumerate(stages)}
    fig = Figure(figsize=(11.0, min(20.0, 1.8 + 0.35 * len(lanes))), layout="constrained")
    ax = fig.add_subplot()
    bars: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for r in records:
        bars.setdefault((r.worker, r.stage), []).append((r.started - t0, max(r.seconds, 1e-3)))
    edge = {"edgecolor": "white", "linewidth": 0.5} if len(records) <= 500 else \
        {"edgecolor": "none"}           # thin gaps tell adjacent tasks apart, while they are few
    for stage in stages:
        for worker, lane in lanes.items():
            if (worker, stage) in bars:
                ax.broken_barh(bars[worker, stage], (lane - 0.4, 0.8), facecolors=colours[stage],
                               **edge)
    ax.set_yticks(range(len(use)), [f"{u.worker} ({100 * u.share:.0f}%)" for u in use],
                  fontsize=7 if len(use) > 12 else 8)
    ax.set_ylim(len(use) - 0.5, -0.5)
    ax.set_xlim(0, max(r.finished for r in records) - t0)
    ax.set_xlabel("seconds since the first task started")
    fig.legend(handles=[Patch(color=colours[s], label=s) for s in stages],
               loc="outside upper center", ncol=min(len(stages), 8), fontsize=8, frameon=False)
    return _png(fig)


def downsized_png(path: Path, max_width: int) -> bytes:
    """``path``'s image as PNG bytes, scaled down to ``max_width`` when wider (mode kept: RGBA
    stays RGBA, gray stays gray). ValueError naming the file when Pillow cannot read it."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            if image.format != "PNG":
                raise ValueError(f"{path}: expected a PNG image, got {image.format}")
            if image.width <= max_width:
                image.load()
                return path.read_bytes()
            height = max(1, round(image.height * max_width / image.width))
            small = image.resize((max_width, height), Image.Resampling.BOX)
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as exc:
        raise ValueError(f"{path}: unreadable image ({exc})") from exc
    buffer = io.BytesIO()
    small.save(buffer, format="PNG")
    return buffer.getvalue()


def _colormap(name: str, n: int | None = None):
    from matplotlib import colormaps

    cmap = colormaps[name]
    return cmap.resampled(n) if n is not None else cmap


def camera_map(model_xy: np.ndarray, gps_xy: np.ndarray | None, unit: str) -> bytes:
    """The camera centres seen from above (X east, Y north), with the GPS positions beside
    them and a line from each centre to its GPS position when there are GPS positions."""
    fig = Figure(figsize=(6.0, 5.0), layout="constrained")
    ax = fig.add_subplot()
    ax.scatter(model_xy[:, 0], model_xy[:, 1], s=14, c="tab:blue", label="camera centre (SfM)")
    if gps_xy is not None:
        ax.scatter(gps_xy[:, 0], gps_xy[:, 1], s=14, marker="x", c="tab:red", label="GPS (EXIF)")
        for (x0, y0), (x1, y1) in zip(model_xy, gps_xy):
            ax.plot([x0, x1], [y0, y1], c="0.6", lw=0.6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"east ({unit})")
    ax.set_ylabel(f"north ({unit})")
    ax.legend(loc="best", fontsize=8)
    return _png(fig)
