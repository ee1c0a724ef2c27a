"""Digital surface model numerics: per-cell heights from points, hole filling, hillshade, errors.

Convention:
    Rasters are (H, W) arrays on a ``tiling.raster.RasterGrid``: row 0 is the north edge, rows
    go south, columns east; ``heights[i, j]`` is the surface height (z up, metres, product
    coordinates) of cell (i, j). NaN marks a cell without a value, in every function here.
    Points (``xy`` (N, 2), ``z`` (N,)) are in the same product coordinates; a point belongs to
    the cell that ``RasterGrid.cell_of_xy`` gives it (half-open cells: a point on an edge goes
    to the cell east / north of it).

A cell's height is a high percentile of the z of its points (90 by default): the top surface
(roofs, canopy) rather than the mean, robust to a few stray points above it. The value
depends only on the cell's own points, so computing it per tile and pasting the blocks into
the mosaic gives the same raster as computing it on the whole grid, bit for bit.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from tiling.raster import RasterGrid

_NEIGHBOURS_4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


def _check_points(xy, z, name: str) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(xy, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"{name}: xy must be (N, 2) points, got shape {xy.shape}")
    if z.shape != (len(xy),):
        raise ValueError(f"{name}: z must be ({len(xy)},) to match xy, got shape {z.shape}")
    return xy, z


def _check_raster(array, name: str) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2 or not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"{name}: expected an (H, W) float raster, got {array.dtype} "
                         f"{array.shape}")
    if np.isinf(array).any():
        raise ValueError(f"{name}: raster holds +-inf; use NaN for cells without a value")
    return array


def cell_heights(xy, z, grid: RasterGrid,
                 percentile: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """The ``percentile`` of the z of each cell's points.

    ``xy`` (N, 2) float64, ``z`` (N,) float64. Returns ``heights`` (H, W) float32 (NaN where a
    cell has no point) and ``counts`` (H, W) int32 (points per cell). Points outside ``grid``
    or with a non-finite coordinate or z are ignored.

    Percentile definition: numpy's default ("linear", Hyndman & Fan type 7). For a cell's
    sorted heights ``z_0 <= ... <= z_{n-1}``, ``h = (n - 1) * percentile / 100``,
    ``k = floor(h)``, ``g = h - k`` and the value is ``z_k + g * (z_{k+1} - z_k)``
    (``z_{k+1}`` taken as ``z_{n-1}`` at the top), evaluated in float64 the way numpy does and
    then rounded to float32. One point gives its own z; 100 gives the maximum, 0 the minimum.
    Vectorised: one ``lexsort`` by (cell, z) and one gather at each cell's group start.
    """
    xy, z = _check_points(xy, z, "cell_heights")
    if not (0.0 <= float(percentile) <= 100.0):
        raise ValueError(f"cell_heights: percentile must be in [0, 100], got {percentile!r}")
    rows, cols = grid.cell_of_xy(xy)
    keep = (rows >= 0) & np.isfinite(z)
    flat = rows[keep] * grid.width + cols[keep]
    zk = z[keep]
    num_cells = grid.height * grid.width
    order = np.lexsort((zk, flat))
    z_sorted = zk[order]
    counts = np.bincount(flat, minlength=num_cells)
    starts = np.cumsum(counts) - counts
    occupied = np.flatnonzero(counts)
    n = counts[occupied]
    h = (n - 1) * (float(percentile) / 100.0)
    k = np.floor(h)
    g = h - k
    k = k.astype(np.int64)
    lo = z_sorted[starts[occupied] + k]
    hi = z_sorted[starts[occupied] + np.minimum(k + 1, n - 1)]
    diff = hi - lo
    value = np.where(g >= 0.5, hi - diff * (1.0 - g), lo + diff * g)
    heights = np.full(num_cells, np.nan, dtype=np.float32)
    heights[occupied] = value.astype(np.float32)
    return heights.reshape(grid.shape), counts.astype(np.int32).reshape(grid.shape)


def rasterize_truth(xy, z, grid: RasterGrid, percentile: float = 90.0) -> np.ndarray:
    """(H, W) float32 reference DSM from ground-truth points, defined exactly as ``cell_heights``.

    Use the same ``percentile`` as the DSM under test, so that both describe the same surface.
    """
    return cell_heights(xy, z, grid, percentile)[0]


def _laplace_solve(values: np.ndarray, fill: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """Harmonic interpolation of ``values`` (H, W) float64 over the cells of ``fill`` (H, W) bool.

    Solves the 4-neighbour discrete Laplace equation on the ``fill`` cells with the other
    cells' values as Dirichlet data and zero flux across the raster border (neighbours outside
    the raster are left out of the stencil), by conjugate gradients. ``hole`` (H, W) int
    numbers the holes (4-connected cells of ``fill`` share a number); each hole is its own
    system with its own step sizes, shift (the mean of its boundary data, for conditioning),
    stopping test and iteration cap, run side by side: a hole's values depend only on the hole
    and its border, bit for bit, whatever other holes the raster (or a window of it) holds.
    Every hole must touch a finite non-fill cell, which makes each system symmetric positive
    definite. Returns (n,) values in ``np.flatnonzero(fill)`` order.
    """
    height, width = values.shape
    flat_values = values.ravel()
    idx = np.flatnonzero(fill)
    n = len(idx)
    rows, cols = np.divmod(idx, width)
    pos = np.full(height * width, -1, dtype=np.int64)
    pos[idx] = np.arange(n)
    _, of = np.unique(hole.ravel()[idx], return_inverse=True)  # hole of each unknown, 0..m-1
    m = int(of.max()) + 1
    degree = np.zeros(n)
    known_value, known_of = [], []
    neighbours = []
    for dr, dc in _NEIGHBOURS_4:
        r, c = rows + dr, cols + dc
        inside = (r >= 0) & (r < height) & (c >= 0) & (c < width)
        nb = np.where(inside, r * width + c, 0)
        unknown = np.where(inside, pos[nb], -1)
        known = inside & (unknown < 0)
        degree += inside
        known_value.append(np.where(known, flat_values[nb], 0.0))
        known_of.append(known)
        neighbours.append(np.where(unknown >= 0, unknown, n))  # index n: a padded zero
    boundary = np.bincount(np.concatenate([of[k] for k in known_of]),
                           weights=np.concatenate([v[k] for v, k in zip(known_value,
                                                                          known_of)]),
                           minlength=m)
    shift = (boundary / np.bincount(np.concatenate([of[k] for k in known_of]),
                                    minlength=m))[of]
    rhs = np.zeros(n)
    for value, known in zip(known_value, known_of):
        rhs += np.where(known, value - shift, 0.0)

    def apply(x: np.ndarray) -> np.ndarray:
        padded = np.append(x, 0.0)
        out = degree * x
        for nb in neighbours:
            out -= padded[nb]
        return out

    def per_hole(a: np.ndarray) -> np.ndarray:
        return np.bincount(of, weights=a, minlength=m)

    x = np.zeros(n)
    r = rhs.copy()
    p = r.copy()
    rr = per_hole(r * r)
    stop = 1e-26 * per_hole(rhs * rhs)
    cap = 2 * np.bincount(of, minlength=m) + 50
    for step in range(int(cap.max())):
        active = (rr > stop) & (step < cap)
        if not active.any():
            break
        ap = apply(p)
        with np.errstate(divide="ignore", invalid="ignore"):
            alpha = np.where(active, rr / per_hole(p * ap), 0.0)
        on = active[of]
        x = np.where(on, x + alpha[of] * p, x)
        r = np.where(on, r - alpha[of] * ap, r)
        rr_new = per_hole(r * r)
        with np.errstate(divide="ignore", invalid="ignore"):
            beta = np.where(active, rr_new / rr, 0.0)
        p = np.where(on, r + beta[of] * p, p)
        rr = np.where(active, rr_new, rr)
    return x + shift


def fill_holes(heights, max_cells: int) -> np.ndarray:
    """Fill small NaN holes of ``heights`` (H, W) by harmonic (Laplace) interpolation.

    A hole is an 8-connected component of NaN cells (cells touching only at a corner belong
    to the same hole, so holes are never split into smaller pieces than the eye sees). Holes
    of at most ``max_cells`` cells are filled; larger ones stay NaN; ``max_cells=0`` fills
    nothing. The filled values solve the discrete Laplace equation (4-neighbour stencil) with
    the hole's finite neighbours as boundary values: the smoothest surface through the border,
    which reproduces a plane exactly in the interior. Holes touching the raster border are
    filled too when small, with zero flux across the border (a mirror condition), so a small
    notch at the edge takes its values from its inner border. Solved in float64 by conjugate
    gradients to a relative residual of 1e-13 (deterministic; all holes in one system, so the
    iterations grow with the diameter of the widest filled hole, the work with the number of
    filled cells); returns a new array of ``heights``' dtype. A raster with no finite cell is
    returned unchanged. Each hole is solved as its own system (``_laplace_solve``), so a
    filled cell depends only on its hole and the hole's border: filling a window of the
    raster that holds a hole and its border gives that hole the same values, bit for bit.
    """
    heights = _check_raster(heights, "fill_holes")
    if isinstance(max_cells, bool) or int(max_cells) != max_cells or max_cells < 0:
        raise ValueError(f"fill_holes: max_cells must be an integer >= 0, got {max_cells!r}")
    out = heights.copy()
    missing = np.isnan(heights)
    if max_cells == 0 or not missing.any() or missing.all():
        return out
    num, labels, stats, _ = cv2.connectedComponentsWithStats(missing.astype(np.uint8),
                                                             connectivity=8, ltype=cv2.CV_32S)
    small = stats[:, cv2.CC_STAT_AREA] <= max_cells
    small[0] = False  # label 0: the finite cells
    fill = small[labels]
    if not fill.any():
        return out
    values = _laplace_solve(heights.astype(np.float64), fill, labels)
    out.ravel()[np.flatnonzero(fill)] = values.astype(out.dtype)
    return out


def _gradient(values: np.ndarray, axis: int) -> np.ndarray:
    """np.gradient along ``axis`` (central differences, one-sided at the ends); 0 if size 1."""
    if values.shape[axis] < 2:
        return np.zeros_like(values)
    return np.gradient(values, axis=axis)


def hillshade(heights, cell_m: float, azimuth_deg: float = 315.0,
              altitude_deg: float = 45.0) -> np.ndarray:
    """(H, W) uint8 shaded relief of ``heights`` (H, W), lit from ``azimuth_deg``/``altitude_deg``.

    The azimuth is measured clockwise from north (315: from the north-west, the cartographic
    default), the altitude above the horizon. Value ``round(255 * max(0, n . l))`` with ``n``
    the unit surface normal from the height gradient (central differences, one-sided at the
    raster border, cell size ``cell_m``) and ``l`` the unit vector toward the light; a flat
    surface gets ``255 * sin(altitude)``. Cells that are NaN, or whose gradient needs a NaN
    neighbour, are 0.
    """
    heights = _check_raster(heights, "hillshade").astype(np.float64)
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"hillshade: cell_m must be positive, got {cell_m!r}")
    dz_dx = _gradient(heights, axis=1) / cell_m  # east
    dz_dy = -_gradient(heights, axis=0) / cell_m  # north: rows go south
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    light = (math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt))
    with np.errstate(invalid="ignore"):
        shade = (-dz_dx * light[0] - dz_dy * light[1] + light[2]) / np.sqrt(
            1.0 + dz_dx ** 2 + dz_dy ** 2)
    shade = np.where(np.isfinite(shade) & ~np.isnan(heights), np.clip(shade, 0.0, 1.0), 0.0)
    return np.rint(255.0 * shade).astype(np.uint8)


def dsm_errors(dsm, truth, tolerance_m: float) -> dict:
    """Accuracy and completeness of a (H, W) ``dsm`` against a (H, W) ``truth`` raster.

    Compared cells are those where both are finite (not NaN). Returns
    ``{"rmse_m", "median_abs_m", "within_tolerance", "cells_compared", "dsm_cells",
    "truth_cells", "completeness"}``: RMSE and median of |dsm - truth| over compared cells,
    the share of compared cells with |dsm - truth| <= ``tolerance_m``, the counts of compared,
    finite-DSM and finite-truth cells, and ``completeness`` = compared / truth cells (the share
    of the truth that the DSM covers). Ratios and errors are NaN when their denominator is 0;
    the keys never change.
    """
    dsm = np.asarray(dsm, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if dsm.ndim != 2 or dsm.shape != truth.shape:
        raise ValueError(f"dsm_errors: dsm {dsm.shape} and truth {truth.shape} must be (H, W) "
                         f"rasters of one shape")
    if not (math.isfinite(tolerance_m) and tolerance_m >= 0):
        raise ValueError(f"dsm_errors: tolerance_m must be >= 0, got {tolerance_m!r}")
    dsm_ok, truth_ok = np.isfinite(dsm), np.isfinite(truth)
    both = dsm_ok & truth_ok
    err = np.abs(dsm[both] - truth[both])
    compared, truth_cells = int(both.sum()), int(truth_ok.sum())
    nan = float("nan")
    return {
        "rmse_m": float(np.sqrt(np.mean(err ** 2))) if compared else nan,
        "median_abs_m": float(np.median(err)) if compared else nan,
        "within_tolerance": float(np.mean(err <= tolerance_m)) if compared else nan,
        "cells_compared": compared,
        "dsm_cells": int(dsm_ok.sum()),
        "truth_cells": truth_cells,
        "completeness": compared / truth_cells if truth_cells else nan,
    }
