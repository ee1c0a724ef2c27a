"""The tile layout of a run: the raster cell from the ground sample distance, tile edges on
cell edges, views assigned to the tiles their (voxel-padded) bounds reach."""

import numpy as np
import pytest

from tiling.grid import TilingConfig
from tiling.ground import GroundFrame
from tiling.layout import layout_tiles, median_gsd_m, raster_cell_m
from tiling.product_frame import ProductFrame

FRAME = GroundFrame(np.eye(3), np.zeros(3))
K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])


def test_the_median_gsd_skips_views_without_a_depth():
    assert median_gsd_m([10.0, None, 30.0, 0.0, 20.0], [K] * 5) == pytest.approx(0.2)
    assert median_gsd_m([None], [K]) is None


def test_the_cell_is_given_or_a_multiple_of_the_gsd_to_two_digits():
    assert raster_cell_m(0.5, 2.0, None) == 0.5
    assert raster_cell_m(None, 2.0, 0.12345) == 0.25
    with pytest.raises(ValueError, match="set dsm.cell_m"):
        raster_cell_m(None, 2.0, None)


def test_tile_edges_lie_on_cell_edges_and_padded_views_reach_their_neighbour_tile():
    bounds = np.array([[0.0, 0.0, 14.5, 10.0], [15.5, 0.0, 20.0, 10.0]])   # tile edge at 15
    counts = np.array([100, 100])
    tiling = TilingConfig(tile_size_m=9.9)
    products = ProductFrame.build(FRAME, np.zeros(3), None)
    layout = layout_tiles(FRAME, tiling, bounds, counts, products=products, cell_m=0.5)
    assert layout.grid.tile_size_m == 10.0                   # the next multiple of the cell
    assert layout.raster.cell_m == 0.5 and layout.raster.width >= 40
    unpadded = [m.tolist() for m in layout.members]
    padded = [m.tolist() for m in layout_tiles(FRAME, tiling, bounds, counts, voxel_size_m=1.0,
                                               products=products, cell_m=0.5).members]
    assert sum(len(m) for m in padded) > sum(len(m) for m in unpadded)
    assert all(set(u) <= set(p) for u, p in zip(unpadded, padded))


def test_non_finite_bounds_are_refused_with_the_count():
    with pytest.raises(ValueError, match="1 non-finite rows"):
        layout_tiles(FRAME, TilingConfig(tile_size_m=10.0),
                     np.array([[0.0, 0, 1, 1], [np.nan] * 4]), np.array([1, 0]))
