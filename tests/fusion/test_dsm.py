"""DSM numerics: per-cell percentiles as numpy defines them, tiled == untiled, hole filling,
hillshade orientation, error metrics."""

import numpy as np
import pytest

from fusion.dsm import cell_heights, dsm_errors, fill_holes, hillshade, rasterize_truth
from tiling.raster import RasterGrid

CELL = 0.1
GRID = RasterGrid(CELL, 5_000_000, 50_000_030, width=40, height=30)  # UTM-size coordinates


def _points(grid: RasterGrid, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random points over the grid and a little beyond, some exactly on lattice edges."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = grid.bounds()
    xy = np.stack([rng.uniform(x0 - 0.3, x1 + 0.3, n), rng.uniform(y0 - 0.3, y1 + 0.3, n)], 1)
    on_edge = rng.random(n) < 0.2
    xy[on_edge, 0] = rng.integers(grid.col0, grid.col0 + grid.width, on_edge.sum()) * grid.cell_m
    z = rng.normal(250.0, 3.0, n)
    return xy, z


@pytest.mark.parametrize("percentile", [0.0, 37.5, 90.0, 100.0])
def test_cell_heights_equal_np_percentile_of_each_cells_points(percentile):
    xy, z = _points(GRID, 20_000, seed=1)
    heights, counts = cell_heights(xy, z, GRID, percentile)
    assert heights.dtype == np.float32 and counts.dtype == np.int32
    assert heights.shape == counts.shape == GRID.shape
    rows, cols = GRID.cell_of_xy(xy)
    for r, c in [(0, 0), (5, 7), (29, 39), (12, 30), (17, 3)]:
        mine = z[(rows == r) & (cols == c)]
        assert counts[r, c] == len(mine) > 0
        assert heights[r, c] == np.float32(np.percentile(mine, percentile))
    assert counts.sum() == (rows >= 0).sum()


def test_percentile_interpolates_linearly_between_order_statistics():
    grid = RasterGrid(1.0, 0, 1, width=3, height=1)
    xy = np.array([[0.5, 0.5]] * 5 + [[1.5, 0.5]] + [[9.0, 0.5]])  # 5 points, 1 point, outside
    z = np.array([4.0, 1.0, 3.0, 2.0, 0.0, 7.0, 100.0])
    heights, counts = cell_heights(xy, z, grid, percentile=90.0)
    # cell 0: sorted 0..4, h = 4 * 0.9 = 3.6 -> 3 + 0.6 * (4 - 3)
    np.testing.assert_allclose(heights[0, 0], 3.6, rtol=1e-7)
    assert heights[0, 1] == 7.0 and np.isnan(heights[0, 2])
    np.testing.assert_array_equal(counts, [[5, 1, 0]])


def test_empty_cells_are_nan_and_non_finite_points_ignored():
    xy = np.array([[0.5, 0.5], [np.nan, 0.5], [1.5, 0.5]])
    z = np.array([2.0, 5.0, np.inf])
    heights, counts = cell_heights(xy, z, RasterGrid(1.0, 0, 1, width=2, height=1))
    assert heights[0, 0] == 2.0 and np.isnan(heights[0, 1])
    np.testing.assert_array_equal(counts, [[1, 0]])
    heights, counts = cell_heights(np.zeros((0, 2)), np.zeros(0), GRID)
    assert np.isnan(heights).all() and (counts == 0).all()
    with pytest.raises(ValueError, match="z must be"):
        cell_heights(xy, z[:2], GRID)


def test_tiled_cell_heights_pasted_into_the_mosaic_equal_the_untiled_raster_exactly():
    xy, z = _points(GRID, 30_000, seed=2)
    full, full_counts = cell_heights(xy, z, GRID)
    mosaic = np.full(GRID.shape, np.nan, dtype=np.float32)
    mosaic_counts = np.full(GRID.shape, -1, dtype=np.int32)
    xe = [-np.inf, 5_000_013 * CELL, 5_000_027 * CELL, np.inf]   # tile edges on the lattice
    ye = [-np.inf, 50_000_011 * CELL, np.inf]
    for i in range(len(ye) - 1):
        for j in range(len(xe) - 1):
            tile = GRID.sub_grid((xe[j], ye[i], xe[j + 1], ye[i + 1]))
            rows, _ = tile.cell_of_xy(xy)
            mine = rows >= 0  # the points of this tile's cells, and only those
            block, block_counts = cell_heights(xy[mine], z[mine], tile)
            rs, cs = GRID.slices(tile)
            mosaic[rs, cs] = block
            mosaic_counts[rs, cs] = block_counts
    np.testing.assert_array_equal(mosaic, full)
    np.testing.assert_array_equal(mosaic_counts, full_counts)
    assert np.isfinite(full).mean() > 0.9


def test_rasterize_truth_is_cell_heights():
    xy, z = _points(GRID, 5000, seed=3)
    np.testing.assert_array_equal(rasterize_truth(xy, z, GRID, 75.0),
                                  cell_heights(xy, z, GRID, 75.0)[0])


def _plane(shape=(20, 24)) -> np.ndarray:
    r, c = np.mgrid[:shape[0], :shape[1]]
    return (300.0 + 0.25 * c - 0.4 * r).astype(np.float32)


def test_fill_holes_reproduces_a_plane_and_leaves_large_holes():
    plane = _plane()
    heights = plane.copy()
    heights[5:8, 6:9] = np.nan          # 3x3 hole, 9 cells
    heights[12:17, 12:18] = np.nan      # 30 cells
    filled = fill_holes(heights, max_cells=9)
    assert filled.dtype == np.float32
    np.testing.assert_allclose(filled[5:8, 6:9], plane[5:8, 6:9], atol=1e-4)
    assert np.isnan(filled[12:17, 12:18]).all()
    known = ~np.isnan(heights)
    np.testing.assert_array_equal(filled[known], heights[known])
    assert np.isnan(heights[5:8, 6:9]).all()  # the input is not modified
    np.testing.assert_array_equal(fill_holes(heights, max_cells=0), heights)


def test_fill_holes_counts_cells_touching_at_a_corner_as_one_hole():
    heights = _plane()
    heights[4:6, 4:6] = np.nan
    heights[6:8, 6:8] = np.nan  # diagonal neighbour of the first block: one 8-connected hole of 8
    assert np.isnan(fill_holes(heights, max_cells=7)[4:8, 4:8]).sum() == 8
    filled = fill_holes(heights, max_cells=8)
    np.testing.assert_allclose(filled, _plane(), atol=1e-4)


def test_fill_holes_fills_small_notches_on_the_border_from_their_inner_side():
    heights = np.full((6, 6), 10.0, dtype=np.float32)
    heights[0, 2:4] = np.nan
    filled = fill_holes(heights, max_cells=2)
    np.testing.assert_allclose(filled[0, 2:4], 10.0, atol=1e-5)
    everything_missing = np.full((3, 3), np.nan, dtype=np.float32)
    assert np.isnan(fill_holes(everything_missing, max_cells=100)).all()


def test_a_hole_is_filled_the_same_to_the_bit_whatever_else_the_raster_holds():
    rng = np.random.default_rng(7)
    rows, cols = np.mgrid[0:80, 0:90]
    heights = 20 + np.sin(cols / 7.0) * 3 + np.cos(rows / 5.0) * 2    # float64: every bit shows
    heights[rng.random(heights.shape) < 0.1] = np.nan
    heights[30:36, 40:47] = np.nan                          # a 42-cell hole
    whole = fill_holes(heights, max_cells=64)
    crop = fill_holes(heights[20:46, 30:57], max_cells=64)  # the hole, its border, fewer others
    np.testing.assert_array_equal(crop[10:16, 10:17], whole[30:36, 40:47])
    assert np.isfinite(whole[30:36, 40:47]).all()


def test_hillshade_is_brighter_on_a_slope_facing_the_light():
    r, c = np.mgrid[:16, :16].astype(np.float64)
    # light from the north-west (315 deg); rows go south, columns east
    facing = 0.1 * c + 0.1 * r          # rises to the south-east: faces the north-west
    away = -facing
    flat = np.zeros((16, 16))
    lit, shaded, level = (hillshade(h, 0.1) for h in (facing, away, flat))
    assert lit.dtype == np.uint8 and lit.shape == (16, 16)
    assert lit.min() > level.max() and level.min() > shaded.max()
    assert level[0, 0] == round(255 * np.sin(np.radians(45)))
    # light from the south-east instead swaps them
    assert hillshade(away, 0.1, azimuth_deg=135).min() > hillshade(facing, 0.1, 135).max()


def test_hillshade_of_missing_cells_is_zero():
    heights = np.zeros((8, 8), dtype=np.float32)
    heights[3, 3] = np.nan
    shade = hillshade(heights, 1.0)
    assert shade[3, 3] == 0 and shade[0, 0] > 0
    assert shade[3, 2] == shade[2, 3] == 0  # their gradient needs the missing cell
    assert shade[2, 2] > 0


def test_dsm_errors_on_a_hand_made_case():
    nan = np.nan
    truth = np.array([[1.0, 2.0, 3.0], [4.0, nan, 6.0]])
    dsm = np.array([[1.1, 2.0, 2.0], [nan, 5.0, 6.3]])
    out = dsm_errors(dsm, truth, tolerance_m=0.2)
    # compared: errors 0.1, 0, -1, 0.3 (cells (0,0), (0,1), (0,2), (1,2))
    assert out["cells_compared"] == 4 and out["dsm_cells"] == 5 and out["truth_cells"] == 5
    np.testing.assert_allclose(out["rmse_m"], np.sqrt((0.01 + 0 + 1 + 0.09) / 4))
    np.testing.assert_allclose(out["median_abs_m"], 0.2)
    assert out["within_tolerance"] == 0.5
    assert out["completeness"] == 0.8
    empty = dsm_errors(np.full((2, 2), nan), np.ones((2, 2)), 0.1)
    assert empty["cells_compared"] == 0 and empty["completeness"] == 0.0
    assert np.isnan(empty["rmse_m"]) and np.isnan(empty["within_tolerance"])
    assert set(empty) == set(out)
    with pytest.raises(ValueError, match="one shape"):
        dsm_errors(dsm, truth[:1], 0.1)
