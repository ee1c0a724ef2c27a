"""The grid's index (``assign_views_to_tiles``: a binary search against the tile edges) gives
the brute-force (V, T) assignment on random layouts: grids of any shape and halo, views inside,
across and outside the grid, empty and NaN bounds."""

import numpy as np
import pytest

from tiling import GroundFrame, TileGrid, assign_views_to_tiles

FRAME = GroundFrame(np.eye(3), np.zeros(3))


def _brute_force(grid: TileGrid, bounds: np.ndarray) -> np.ndarray:
    halos = grid.halo_bounds()
    b = bounds[:, None, :]
    hit = ((b[..., 0] <= halos[None, :, 2]) & (b[..., 2] >= halos[None, :, 0])
           & (b[..., 1] <= halos[None, :, 3]) & (b[..., 3] >= halos[None, :, 1]))
    valid = np.isfinite(bounds).all(axis=1) & (bounds[:, 0] <= bounds[:, 2]) \
        & (bounds[:, 1] <= bounds[:, 3])
    return hit & valid[:, None]


@pytest.mark.parametrize("seed", range(12))
def test_index_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    rows, cols = (int(n) for n in rng.integers(1, 12, 2))
    size = float(rng.uniform(0.5, 20))
    grid = TileGrid(FRAME, tuple(rng.uniform(-50, 50, 2)), size, rows, cols,
                    float(rng.choice([0.0, rng.uniform(0, size)])))
    lo = np.array(grid.origin_uv) - 2 * size
    hi = np.array(grid.origin_uv) + np.array([cols, rows]) * size + 2 * size
    views = 300
    corner = rng.uniform(lo, hi, (views, 2))
    extent = rng.exponential(size, (views, 2)) * rng.choice([0.0, 1.0], (views, 1), p=[.1, .9])
    bounds = np.concatenate([corner, corner + extent], axis=1)
    bounds[rng.random(views) < 0.05] = np.nan                        # no filtered point
    flipped = rng.random(views) < 0.05                               # empty (u0 > u1)
    bounds[flipped, 0], bounds[flipped, 2] = bounds[flipped, 2] + 1, bounds[flipped, 0]
    edges_u, edges_v = grid.edges()                                  # bounds on tile edges
    on_edge = rng.random(views) < 0.1
    bounds[on_edge, 0] = rng.choice(edges_u, on_edge.sum())
    bounds[on_edge, 3] = rng.choice(edges_v, on_edge.sum())
    bounds[on_edge, 2] = np.maximum(bounds[on_edge, 2], bounds[on_edge, 0])
    bounds[on_edge, 1] = np.minimum(bounds[on_edge, 1], bounds[on_edge, 3])
    assignment = assign_views_to_tiles(grid, bounds)
    expected = _brute_force(grid, bounds)
    np.testing.assert_array_equal(assignment.matrix(), expected)
    for t in range(grid.num_tiles):
        np.testing.assert_array_equal(assignment.views_of_tile(t), np.flatnonzero(expected[:, t]))
    for v in range(views):
        np.testing.assert_array_equal(assignment.tiles_of_view(v), np.flatnonzero(expected[v]))
