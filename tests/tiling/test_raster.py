"""Raster grid: lattice-exact edges at UTM coordinates, half-open cells, exact partitions."""

import json

import numpy as np
import pytest

from tiling.raster import RasterGrid

CELL = 0.1
UTM_X, UTM_Y = 500_000.0, 5_000_000.0


def test_covering_at_utm_coordinates_is_lattice_aligned_and_tight():
    bounds = (UTM_X + 0.123, UTM_Y + 7.77, UTM_X + 12.345, UTM_Y + 9.01)
    grid = RasterGrid.covering(bounds, CELL)
    x0, y0, x1, y1 = grid.bounds()
    # edges are integer lattice indices times the cell, bit for bit
    assert x0 == grid.col0 * CELL and x1 == (grid.col0 + grid.width) * CELL
    assert y1 == grid.row0 * CELL and y0 == (grid.row0 - grid.height) * CELL
    assert (grid.col0, grid.row0) == (5_000_001, 50_000_091)
    assert (grid.width, grid.height) == (123, 14)
    np.testing.assert_array_equal(grid.x_edges(), (grid.col0 + np.arange(124)) * CELL)
    np.testing.assert_array_equal(grid.y_edges(), (grid.row0 - np.arange(15)) * CELL)
    # it holds the corners of the (closed) bounds, and no row or column is spare
    rows, cols = grid.cell_of_xy(np.array([[bounds[0], bounds[1]], [bounds[2], bounds[3]]]))
    np.testing.assert_array_equal(rows, [grid.height - 1, 0])
    np.testing.assert_array_equal(cols, [0, grid.width - 1])


def test_covering_a_maximum_on_a_lattice_edge_adds_the_cell_beyond_it():
    x_edge = 5_000_123 * CELL
    grid = RasterGrid.covering((x_edge - 0.25, UTM_Y, x_edge, UTM_Y), CELL)
    assert grid.col0 + grid.width - 1 == 5_000_123  # the column whose west edge is x_edge
    assert grid.height == 1
    assert RasterGrid.covering((1.0, 2.0, 1.0, 2.0), 0.5).shape == (1, 1)


def test_points_on_edges_belong_to_the_cell_east_and_north_of_them():
    grid = RasterGrid(CELL, 5_000_000, 50_000_010, width=4, height=3)
    x_edges, y_edges = grid.x_edges(), grid.y_edges()
    xy = np.array([[x_edges[0], y_edges[3]],     # south-west corner: first column, last row
                   [x_edges[1], y_edges[1]],     # inner corner: column 1, row 0 (north of it)
                   [x_edges[4], y_edges[2]],     # east outer edge: outside
                   [x_edges[2], y_edges[0]],     # north outer edge: outside
                   [np.nextafter(x_edges[1], 0), np.nextafter(y_edges[1], np.inf)],
                   [x_edges[3] + 0.05, y_edges[2] + 0.05],
                   [np.nan, y_edges[1]]])
    rows, cols = grid.cell_of_xy(xy)
    np.testing.assert_array_equal(rows, [2, 0, -1, -1, 0, 1, -1])
    np.testing.assert_array_equal(cols, [0, 1, -1, -1, 0, 3, -1])


def test_every_lattice_edge_at_utm_scale_is_owned_by_the_cell_east_and_north_of_it():
    # at y ~ 5e6 a plain floor(y / 0.1) puts a fifth of these edge points in the wrong row
    grid = RasterGrid(CELL, 5_000_000, 50_002_000, width=2000, height=2000)
    x, y = grid.x_edges()[:-1], grid.y_edges()[1:]  # west edges of columns, south edges of rows
    inside = np.full(2000, grid.centres()[0, 0, 0])
    rows, cols = grid.cell_of_xy(np.stack([x, np.full_like(x, grid.centres()[0, 0, 1])], axis=1))
    np.testing.assert_array_equal(cols, np.arange(2000))
    np.testing.assert_array_equal(rows, 0)
    rows, cols = grid.cell_of_xy(np.stack([inside, y], axis=1))
    np.testing.assert_array_equal(rows, np.arange(2000))
    np.testing.assert_array_equal(cols, 0)


def test_centres_lie_in_their_own_cells():
    grid = RasterGrid(CELL, 5_000_007, 50_000_020, width=6, height=5)
    centres = grid.centres()
    assert centres.shape == (5, 6, 2) and centres.dtype == np.float64
    rows, cols = grid.cell_of_xy(centres.reshape(-1, 2))
    np.testing.assert_array_equal(rows.reshape(5, 6), np.repeat(np.arange(5)[:, None], 6, 1))
    np.testing.assert_array_equal(cols.reshape(5, 6), np.repeat(np.arange(6)[None, :], 5, 0))
    assert centres[0, 0, 0] == 5_000_007.5 * CELL and centres[4, 0, 1] == 50_000_015.5 * CELL


def test_transform_maps_pixel_corners_to_lattice_edges():
    grid = RasterGrid(CELL, 5_000_001, 50_000_091, width=123, height=13)
    t = grid.transform()
    assert (t.a, t.b, t.d, t.e) == (CELL, 0.0, 0.0, -CELL)
    assert t @ (0, 0) == (grid.bounds()[0], grid.bounds()[3])
    x, y = t @ (grid.width, grid.height)
    assert np.isclose(x, grid.bounds()[2], rtol=0, atol=1e-9)
    assert np.isclose(y, grid.bounds()[1], rtol=0, atol=1e-9)


@pytest.mark.parametrize("x_cuts,y_cuts", [
    ([5_000_010 * CELL, 5_000_025 * CELL], [50_000_004 * CELL]),        # on lattice edges
    ([500_001.2345, 500_003.0001], [5_000_000.55, 5_000_001.21]),       # anywhere
])
def test_sub_grids_of_a_plane_partition_cover_every_cell_exactly_once(x_cuts, y_cuts):
    grid = RasterGrid(CELL, 5_000_000, 50_000_020, width=40, height=25)
    xe = np.concatenate([[-np.inf], x_cuts, [np.inf]])
    ye = np.concatenate([[-np.inf], y_cuts, [np.inf]])
    cover = np.zeros(grid.shape, dtype=np.int64)
    centres = grid.centres()
    for i in range(len(ye) - 1):
        for j in range(len(xe) - 1):
            rect = (xe[j], ye[i], xe[j + 1], ye[i + 1])
            sub = grid.sub_grid(rect)
            assert sub is not None
            rs, cs = grid.slices(sub)
            cover[rs, cs] += 1
            c = centres[rs, cs]
            assert ((c[..., 0] >= rect[0]) & (c[..., 0] < rect[2]) & (c[..., 1] >= rect[1])
                    & (c[..., 1] < rect[3])).all()
            np.testing.assert_array_equal(sub.centres(), c)  # same lattice, same floats
    np.testing.assert_array_equal(cover, 1)


def test_sub_grid_on_lattice_edges_and_empty_rectangles():
    grid = RasterGrid(1.0, 10, 20, width=10, height=10)  # x in [10, 20), y in [10, 20)
    sub = grid.sub_grid((12.0, 15.0, 14.0, 17.0))
    assert sub == RasterGrid(1.0, 12, 17, width=2, height=2)
    assert grid.window(sub) == (3, 2)
    assert grid.sub_grid((20.0, 10.0, 30.0, 20.0)) is None    # east of the grid
    assert grid.sub_grid((12.0, 15.0, 12.4, 17.0)) is None    # no centre inside
    assert grid.sub_grid((-np.inf, -np.inf, np.inf, np.inf)) == grid
    with pytest.raises(ValueError, match="bounds"):
        grid.sub_grid((np.nan, 0.0, 1.0, 1.0))


def test_window_rejects_other_lattices_and_grids_outside():
    grid = RasterGrid(CELL, 5_000_000, 50_000_020, width=40, height=25)
    assert grid.window(grid) == (0, 0)
    with pytest.raises(ValueError, match="different lattices"):
        grid.window(RasterGrid(0.2, 2_500_000, 25_000_010, width=2, height=2))
    with pytest.raises(ValueError, match="inside"):
        grid.window(RasterGrid(CELL, 5_000_039, 50_000_020, width=2, height=1))
    with pytest.raises(ValueError, match="inside"):
        grid.window(RasterGrid(CELL, 5_000_000, 50_000_021, width=1, height=1))


def test_to_dict_round_trips_exactly_through_json():
    grid = RasterGrid(0.1, 5_000_001, -50_000_091, width=123, height=13)
    back = RasterGrid.from_dict(json.loads(json.dumps(grid.to_dict())))
    assert back == grid and back.cell_m == 0.1 and isinstance(back.col0, int)
    with pytest.raises(ValueError, match="unknown"):
        RasterGrid.from_dict({**grid.to_dict(), "origin": 0})


def test_invalid_grids_are_refused():
    with pytest.raises(ValueError, match="cell_m"):
        RasterGrid(0.0, 0, 0, 1, 1)
    with pytest.raises(ValueError, match="col0"):
        RasterGrid(1.0, 0.5, 0, 1, 1)
    with pytest.raises(ValueError, match="at least one"):
        RasterGrid(1.0, 0, 0, 0, 1)
    with pytest.raises(ValueError, match="bounds"):
        RasterGrid.covering((1.0, 0.0, 0.0, 1.0), 1.0)
