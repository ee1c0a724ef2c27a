"""A tile's cloud as arrays: the rows a tile keeps with their merge keys and views, parts in
view order, voxel means ordered by their first point."""

import numpy as np
import torch

from fusion.backproject import ViewPoints
from fusion.tile_cloud import TileAssembler, TileCloud, concat, merge_keys, view_part, voxel_average


def _view_points(points, pixels, c_geo=None, num_consistent=None):
    n = len(points)
    return ViewPoints(points=torch.tensor(points, dtype=torch.float64),
                      colors=torch.arange(3 * n, dtype=torch.uint8).reshape(n, 3),
                      normals=None,
                      c_geo=torch.tensor(c_geo if c_geo is not None else [0.5] * n),
                      num_consistent=torch.tensor(num_consistent or [2] * n, dtype=torch.int32),
                      pixel_index=torch.tensor(pixels, dtype=torch.int64),
                      view_index=torch.zeros(n, dtype=torch.int32))


def test_a_view_part_keeps_the_tiles_rows_with_their_keys_and_view():
    vp = _view_points([[0, 0, 1], [1, 0, 1], [2, 0, 1]], [5, 9, 70000])
    part = view_part(vp, 3, np.array([True, False, True]))
    np.testing.assert_array_equal(part.points, [[0, 0, 1], [2, 0, 1]])
    np.testing.assert_array_equal(part.keys, [3 * 2**32 + 5, 3 * 2**32 + 70000])
    np.testing.assert_array_equal(part.view, [3, 3])
    np.testing.assert_array_equal(part.colors, [[0, 1, 2], [6, 7, 8]])


def test_parts_in_view_order_give_ascending_keys_and_no_parts_an_empty_cloud():
    a = view_part(_view_points([[0, 0, 1]], [7]), 1, np.array([True]))
    b = view_part(_view_points([[1, 0, 1], [2, 0, 1]], [0, 3]), 4, np.array([True, True]))
    cloud = concat([a, b], colors=True, normals=False)
    assert len(cloud) == 3 and (np.diff(cloud.keys) > 0).all()
    np.testing.assert_array_equal(cloud.view, [1, 4, 4])
    empty = concat([], colors=True, normals=True)
    assert len(empty) == 0 and empty.colors.shape == (0, 3) and empty.normals.shape == (0, 3)


def test_voxel_means_keep_the_first_key_and_the_largest_count():
    cloud = TileCloud(points=np.array([[0.1, 0, 0], [5.1, 0, 0], [0.3, 0, 0], [5.5, 0, 0]]),
                      colors=np.array([[10, 0, 0], [0, 0, 0], [20, 0, 0], [0, 0, 100]], np.uint8),
                      normals=None, c_geo=np.array([1, 2, 3, 4], np.float32),
                      num_consistent=np.array([1, 5, 2, 3], np.int32),
                      keys=merge_keys(0, [10, 11, 12, 13]))
    voxels = np.array([[1, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0]])   # voxel (1,0,0) first by key
    out = voxel_average(cloud, voxels)
    np.testing.assert_allclose(out.points, [[0.2, 0, 0], [5.3, 0, 0]])
    np.testing.assert_array_equal(out.keys, merge_keys(0, [10, 11]))
    np.testing.assert_array_equal(out.colors, [[15, 0, 0], [0, 0, 50]])
    np.testing.assert_allclose(out.c_geo, [2, 3])
    np.testing.assert_array_equal(out.num_consistent, [2, 5])


def _grid():
    from tiling.grid import TileGrid
    from tiling.ground import GroundFrame

    return TileGrid(GroundFrame(np.eye(3), np.zeros(3)), (0.0, 0.0), 10.0, 1, 3)  # u cores


def test_an_assembler_gives_each_point_to_the_one_tile_whose_core_holds_it():
    grid = _grid()
    a = _view_points([[1, 0, 0], [12, 0, 0], [25, 0, 0], [10, 0, 0]], [0, 1, 2, 3])
    b = _view_points([[19, 5, 0], [21, 5, 0]], [4, 8])
    assembler = TileAssembler(grid, [0, 1, 2], voxel_size_m=None, colors=True, normals=False)
    assembler.add_view(a, 2, [0, 1, 2])
    assembler.add_view(b, 5, [1, 2])
    clouds = [assembler.cloud(t) for t in range(3)]
    np.testing.assert_array_equal(clouds[0].points[:, 0], [1])
    np.testing.assert_array_equal(clouds[1].points[:, 0], [12, 10, 19])      # 10: on an edge
    np.testing.assert_array_equal(clouds[2].points[:, 0], [25, 21])
    keys = np.concatenate([c.keys for c in clouds])
    assert len(np.unique(keys)) == 6 and all((np.diff(c.keys) > 0).all() for c in clouds)


def test_with_voxels_a_point_goes_to_the_tile_of_its_voxels_centre():
    grid = _grid()
    # voxels of 4 m: u in [8, 12) has its centre at 10, in tile 1; both points become one
    vp = _view_points([[9.0, 1, 0], [11.0, 1, 0], [3.0, 1, 0]], [0, 1, 2])
    assembler = TileAssembler(grid, [0, 1], voxel_size_m=4.0, colors=True, normals=False)
    assembler.add_view(vp, 0, [0, 1])
    tile0, tile1 = assembler.cloud(0), assembler.cloud(1)
    np.testing.assert_allclose(tile1.points[:, 0], [10.0])
    np.testing.assert_array_equal(tile1.keys, [0])          # the voxel keeps its first key
    np.testing.assert_allclose(tile0.points[:, 0], [3.0])
