"""The tile layout of a run: grid, raster and view-to-tile assignment from the views' ground
bounds, and the ground sample distance the raster's cell is taken from. No I/O.

Convention: bounds are ground (u, v) rectangles ``(u0, v0, u1, v1)`` in metres of the
``GroundFrame`` (a view whose filter kept no point has NaN bounds); the raster is in product
(x, y) coordinates (``ProductFrame``), its cell edges on the lattice the tile edges are aligned
to, so every raster cell lies in exactly one tile core.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tiling.assign import assign_views_to_tiles
from tiling.grid import TileGrid, TilingConfig, align_grid, plan_tile_grid
from tiling.ground import GroundFrame
from tiling.product_frame import ProductFrame
from tiling.raster import RasterGrid


@dataclass(frozen=True, eq=False)
class TileLayout:
    """The grid, the views of each tile (indices into the bounds given, ascending, one array
    per grid tile) and the raster (None without one)."""

    grid: TileGrid
    members: tuple[np.ndarray, ...]
    raster: RasterGrid | None


def ground_sample_distance_m(depth_m: float, K: np.ndarray) -> float:
    """The ground sample distance of a view at ``depth_m``: depth over the mean focal length
    (pixels) of its (3, 3) intrinsics ``K``."""
    return depth_m / (0.5 * (K[0, 0] + K[1, 1]))


def median_gsd_m(depths_m: Sequence[float | None], intrinsics: Sequence[np.ndarray]
                 ) -> float | None:
    """The median ground sample distance of views at ``depths_m`` (one per view; None or 0:
    no depth known, left out) with (3, 3) ``intrinsics``; None when no view has a depth."""
    gsds = [ground_sample_distance_m(d, K) for d, K in zip(depths_m, intrinsics) if d]
    return float(np.median(gsds)) if gsds else None


def raster_cell_m(cell_m: float | None, gsd_multiple: float, gsd_m: float | None) -> float:
    """The raster's cell: ``cell_m`` when given, else ``gsd_multiple`` x the median ground
    sample distance ``gsd_m``, rounded to two significant digits; ValueError without either."""
    if cell_m is not None:
        return float(cell_m)
    if gsd_m is None:
        raise ValueError("dsm: no view has a depth to take the ground sample distance from; "
                         "set dsm.cell_m")
    return float(f"{gsd_multiple * gsd_m:.2g}")


def layout_tiles(frame: GroundFrame, tiling: TilingConfig, bounds: np.ndarray,
                 counts: np.ndarray, voxel_size_m: float | None = None,
                 products: ProductFrame | None = None, cell_m: float | None = None
                 ) -> TileLayout:
    """Cut the ground under the views into tiles and assign each view to the tiles it reaches.

    ``bounds`` (V, 4) ground rectangles and ``counts`` (V,) point counts of the views that kept
    points (all finite). With ``cell_m`` (and ``products``) the tile edges move onto the
    raster's cell edges (``align_grid``) and the layout holds the raster covering the views'
    bounds. With voxels a point goes to the tile of its voxel's centre, up to a voxel away from
    it, so each view's bounds are padded by ``voxel_size_m`` before assigning.
    """
    bounds = np.asarray(bounds, dtype=np.float64).reshape(-1, 4)
    if not len(bounds) or not np.isfinite(bounds).all():
        raise ValueError(f"layout_tiles: expected (V, 4) finite ground bounds, V >= 1, got "
                         f"{bounds.shape} with {int((~np.isfinite(bounds)).any(axis=1).sum())} "
                         "non-finite rows")
    grid = plan_tile_grid(frame, tiling, bounds, counts)
    raster = None
    if cell_m is not None:
        grid = align_grid(grid, cell_m, products.offset[:2])
        union = np.concatenate([bounds[:, :2].min(axis=0), bounds[:, 2:].max(axis=0)])
        raster = RasterGrid.covering(products.uv_to_xy(union), cell_m)
    if voxel_size_m is not None:
        bounds = bounds + np.array([-voxel_size_m, -voxel_size_m, voxel_size_m, voxel_size_m])
    assignment = assign_views_to_tiles(grid, bounds)
    return TileLayout(grid, tuple(assignment.views_of_tile(t) for t in range(grid.num_tiles)),
                      raster)
