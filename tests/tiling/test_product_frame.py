"""The products' frame (CRS or local ground) and tile grids aligned to the raster lattice."""

from __future__ import annotations

import numpy as np
import pytest

from tiling import GroundFrame, ProductFrame, TileGrid, align_grid, crs_ground_frame
from tiling.raster import RasterGrid


def cameras(centres: np.ndarray) -> np.ndarray:
    """Nadir cameras at ``centres`` (V, 3): cam_from_world with x_cam = R (p - c)."""
    R = np.diag([1.0, -1.0, -1.0])
    T = np.tile(np.eye(4), (len(centres), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = -centres @ R.T
    return T


def test_crs_products_are_the_file_coordinates():
    world_offset = np.array([500_000.0, 5_000_000.0, 0.0])
    centres = np.array([[10.0, 20.0, 300.0], [30.0, -20.0, 310.0]])
    frame = crs_ground_frame(cameras(centres))
    np.testing.assert_allclose(frame.origin_world, centres.mean(axis=0))
    products = ProductFrame.build(frame, world_offset, "EPSG:32632")
    points_file = np.array([[500_012.345, 5_000_001.234, 150.5]])
    product = products.from_file(points_file)
    np.testing.assert_allclose(product, points_file, rtol=0, atol=1e-9)
    np.testing.assert_allclose(products.to_world(product), points_file - world_offset, atol=1e-9)
    assert ProductFrame.from_dict(products.to_dict()).offset.tolist() == products.offset.tolist()


def test_local_products_are_ground_coordinates():
    angle = np.deg2rad(30)
    R = np.array([[np.cos(angle), np.sin(angle), 0], [-np.sin(angle), np.cos(angle), 0],
                  [0, 0, 1.0]])
    ground = GroundFrame(R, np.array([5.0, 6.0, 100.0]))
    products = ProductFrame.build(ground, np.zeros(3), None)
    p = np.array([[15.0, 6.0, 0.0]])
    assert products.is_local
    np.testing.assert_allclose(products.from_world(p), ground.to_ground(p))
    np.testing.assert_allclose(products.to_world(products.from_world(p)), p, atol=1e-12)
    with pytest.raises(ValueError, match="axis-aligned"):
        ProductFrame.build(ground, np.zeros(3), "EPSG:32632")


def test_aligned_tiles_partition_the_raster_cells():
    cell, offset = 0.37, np.array([500_000.0 - 12.3, 5_000_000.0 + 4.56])
    grid = TileGrid(GroundFrame(np.eye(3), np.zeros(3)), (-40.123, -25.77), 13.0, 3, 4)
    aligned = align_grid(grid, cell, offset)
    steps = aligned.tile_size_m / cell
    assert abs(steps - round(steps)) < 1e-9 and aligned.tile_size_m >= grid.tile_size_m
    edges = (np.asarray(aligned.origin_uv) + offset) / cell
    np.testing.assert_allclose(edges, np.round(edges), atol=1e-6)
    # every cell of a raster over the grid lies in exactly one tile core, whole
    bounds = np.concatenate([np.asarray(grid.origin_uv) + offset - 5,
                             np.asarray(grid.origin_uv) + offset + [4 * 13 + 5, 3 * 13 + 5]])
    raster = RasterGrid.covering(bounds, cell)
    owners = np.zeros((raster.height, raster.width), int)
    for t, core in enumerate(aligned.core_bounds()):
        sub = raster.sub_grid(core + np.tile(offset, 2))
        if sub is None:
            continue
        rows, cols = raster.slices(sub)
        owners[rows, cols] += 1
        corners = np.array(sub.bounds()) - np.tile(offset, 2)   # the sub-grid's own edges
        inside = aligned.tile_of_uv(np.array([corners[:2] + 1e-6, corners[2:] - 1e-6]))
        assert (inside == t).all()
    assert (owners == 1).all()
