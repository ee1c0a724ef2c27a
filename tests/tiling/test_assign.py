"""View-to-tile assignment: exact small cases and the covering guarantee on random views."""

import numpy as np
import pytest

from tiling.assign import assign_views_to_tiles
from tiling.ground import GroundFrame, ground_bounds
from tiling.grid import TileGrid

IDENTITY = GroundFrame(np.eye(3), np.zeros(3))


def _tiles(assignment, view):
    return sorted(assignment.tiles_of_view(view).tolist())


@pytest.mark.parametrize("halo, expected", [
    (0.0, [[4], [4], [0, 1, 3, 4], [], [2, 5, 8]]),
    (2.0, [[0, 1, 3, 4], [4], [0, 1, 3, 4], [], [1, 2, 4, 5, 7, 8]]),
])
def test_exact_assignment_on_a_3x3_grid(halo, expected):
    grid = TileGrid(IDENTITY, (0.0, 0.0), 10.0, 3, 3, halo_m=halo)  # cells of 10 m from 0 to 30
    views = np.array([[11.0, 11.0, 12.0, 12.0],    # near the lower-left corner of the centre tile
                      [13.0, 13.0, 17.0, 17.0],    # well inside the centre tile
                      [5.0, 5.0, 10.0, 10.0],      # touches the centre tile at its corner point
                      [np.nan] * 4,                # a view without points
                      [21.0, -50.0, 90.0, 80.0]])  # past the right edge, near column 1
    assignment = assign_views_to_tiles(grid, views)
    assert [_tiles(assignment, v) for v in range(len(views))] == expected
    # both directions of the incidence agree
    for t in range(grid.num_tiles):
        assert assignment.views_of_tile(t).tolist() == [v for v in range(len(views)) if t in expected[v]]


def test_every_point_of_a_view_lies_in_a_tile_the_view_feeds():
    rng = np.random.default_rng(0)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    frame = GroundFrame(R * np.sign(np.linalg.det(R)), rng.normal(size=3) * 10)
    grid = TileGrid(frame, (-50.0, -50.0), 12.5, 8, 8, halo_m=3.0)
    views = []
    for _ in range(40):
        centre = rng.uniform(-70, 70, size=2)
        extent = rng.uniform(1, 30, size=2)
        uv = centre + rng.uniform(-1, 1, size=(300, 2)) * extent
        uv[:30, 0] = rng.choice(grid.edges()[0], 30)  # points exactly on grid lines
        views.append(frame.to_world(np.column_stack([uv, rng.uniform(-5, 5, len(uv))])))
    bounds = np.stack([ground_bounds(frame, p) for p in views])
    assignment = assign_views_to_tiles(grid, bounds)
    for v, points in enumerate(views):
        fed = assignment.tiles_of_view(v)
        assert np.isin(grid.tile_of_points(points), fed).all()
        # so is every point within reach of a tile's core: the tile's halo
        for t in range(grid.num_tiles):
            if grid.halo_mask(t, points).any():
                assert t in fed
    # the incidence equals brute-force intersection of closed bounds with closed halos
    halos = grid.halo_bounds()
    brute = ((bounds[:, None, 0] <= halos[None, :, 2]) & (bounds[:, None, 2] >= halos[None, :, 0])
             & (bounds[:, None, 1] <= halos[None, :, 3]) & (bounds[:, None, 3] >= halos[None, :, 1]))
    np.testing.assert_array_equal(assignment.matrix(), brute)


def test_bad_bounds_shape_is_an_error():
    grid = TileGrid(IDENTITY, (0.0, 0.0), 10.0, 2, 2)
    with pytest.raises(ValueError, match=r"\(V, 4\)"):
        assign_views_to_tiles(grid, np.zeros((3, 3)))
