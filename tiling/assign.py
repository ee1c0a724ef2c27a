"""Which views each tile must read: view ground bounds against tile halos.

Convention:
    View bounds are ground-frame AABBs (u0, v0, u1, v1) of the view's filtered 3D points (NaN
    when the view has none), in the ``GroundFrame`` of the ``TileGrid``. A view feeds a tile when
    its bounds intersect the tile's *halo*, not just its core: the tile's operation reads every
    point within ``halo_m`` of its core (de-duplication, neighbourhood outlier tests), and a view
    whose points all fall just outside the core still supplies such neighbours. With
    ``halo_m = 0`` halo and core coincide. The test is closed (touching counts), so a point on
    a border is always covered. Every point of a view lies in the core of a tile that view is
    assigned to, because the points' core lies inside their own bounds' halo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiling.grid import TileGrid


@dataclass(frozen=True, eq=False)
class ViewTileAssignment:
    """View-tile incidence, stored both ways.

    Fields:
        num_cols: columns of the grid (flat tile index = row * num_cols + col).
        row_range, col_range: (V, 2) int64 inclusive ranges of the tiles a view feeds
            ((0, -1) for a view that feeds none).
        tile_ptr: (T + 1,) int64; the views of tile t are ``tile_views[tile_ptr[t]:tile_ptr[t + 1]]``.
        tile_views: (P,) int64 view indices, ascending within each tile.
    """

    num_cols: int
    row_range: np.ndarray
    col_range: np.ndarray
    tile_ptr: np.ndarray
    tile_views: np.ndarray

    @property
    def num_views(self) -> int:
        return len(self.row_range)

    @property
    def num_tiles(self) -> int:
        return len(self.tile_ptr) - 1

    def views_of_tile(self, tile: int) -> np.ndarray:
        """(k,) int64 views whose bounds meet the halo of ``tile``, ascending."""
        return self.tile_views[self.tile_ptr[tile]:self.tile_ptr[tile + 1]]

    def tiles_of_view(self, view: int) -> np.ndarray:
        """(k,) int64 flat indices of the tiles ``view`` feeds, ascending."""
        (r0, r1), (c0, c1) = self.row_range[view], self.col_range[view]
        rows, cols = np.meshgrid(np.arange(r0, r1 + 1), np.arange(c0, c1 + 1), indexing="ij")
        return (rows * self.num_cols + cols).reshape(-1)

    def matrix(self) -> np.ndarray:
        """(V, T) bool incidence; for small scenes and tests only."""
        out = np.zeros((self.num_views, self.num_tiles), dtype=bool)
        tiles = np.repeat(np.arange(self.num_tiles), np.diff(self.tile_ptr))
        out[self.tile_views, tiles] = True
        return out


def _ranges(inner_edges: np.ndarray, lo: np.ndarray, hi: np.ndarray, halo: float):
    """First and last cell (inclusive) whose closed halo meets [lo, hi], per view.

    Cell c spans [E[c] - halo, E[c + 1] + halo] with E[0] = -inf and E[n] = +inf, ``inner_edges``
    being E[1..n-1]. Cell c meets [lo, hi] iff E[c + 1] + halo >= lo and E[c] - halo <= hi.
    """
    first = np.searchsorted(inner_edges + halo, lo, side="left")
    last = np.searchsorted(inner_edges - halo, hi, side="right")
    return first, last


def assign_views_to_tiles(grid: TileGrid, view_bounds_uv: np.ndarray) -> ViewTileAssignment:
    """Tiles whose halo meets each view's ground bounds, (V, 4) (u0, v0, u1, v1) -> assignment.

    Views with non-finite or empty (u0 > u1 or v0 > v1) bounds feed no tile. Cost is
    O(V log(rows + cols) + P), P = number of (view, tile) pairs; no (V, T) matrix is formed.
    """
    bounds = np.asarray(view_bounds_uv, dtype=np.float64)
    if bounds.ndim != 2 or bounds.shape[1] != 4:
        raise ValueError(f"assign_views_to_tiles: view bounds must be (V, 4), got {bounds.shape}")
    num_views = len(bounds)
    valid = (np.isfinite(bounds).all(axis=1) & (bounds[:, 0] <= bounds[:, 2])
             & (bounds[:, 1] <= bounds[:, 3]))
    safe = np.where(valid[:, None], bounds, 0.0)
    eu, ev = grid.edges()
    c0, c1 = _ranges(eu[1:-1], safe[:, 0], safe[:, 2], grid.halo_m)
    r0, r1 = _ranges(ev[1:-1], safe[:, 1], safe[:, 3], grid.halo_m)
    empty = np.array([0, -1])
    row_range = np.where(valid[:, None], np.stack([r0, r1], axis=1), empty).astype(np.int64)
    col_range = np.where(valid[:, None], np.stack([c0, c1], axis=1), empty).astype(np.int64)

    n_rows = row_range[:, 1] - row_range[:, 0] + 1
    n_cols = col_range[:, 1] - col_range[:, 0] + 1
    counts = n_rows * n_cols
    views = np.repeat(np.arange(num_views), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    rows = row_range[views, 0] + local // n_cols[views]
    cols = col_range[views, 0] + local % n_cols[views]
    tiles = rows * grid.num_cols + cols
    order = np.lexsort((views, tiles))
    tile_ptr = np.concatenate([[0], np.cumsum(np.bincount(tiles, minlength=grid.num_tiles))])
    return ViewTileAssignment(grid.num_cols, row_range, col_range, tile_ptr.astype(np.int64),
                              views[order].astype(np.int64))
