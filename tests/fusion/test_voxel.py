"""Voxel averaging on a grid fixed to the frame's origin: exact means, one row per voxel, and
the same result for any split of the points that keeps each voxel's points in order."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.voxel import VoxelGroups, voxel_centres, voxel_index


def test_index_and_centres_follow_the_frame_origin():
    points = np.array([[0.0, 0.0, 0.0], [0.99, 1.0, -0.01], [-1e-9, 2.5, 3.0]])
    index = voxel_index(points, 1.0)
    np.testing.assert_array_equal(index, [[0, 0, 0], [0, 1, -1], [-1, 2, 3]])
    np.testing.assert_array_equal(voxel_centres(index, 2.0), [[1, 1, 1], [1, 3, -1], [-1, 5, 7]])
    with pytest.raises(ValueError, match="finite"):
        voxel_index(np.array([[np.nan, 0, 0]]), 1.0)


def test_means_counts_and_max_per_voxel():
    points = np.array([[0.1, 0.1, 0.1], [5.2, 0.0, 0.0], [0.3, 0.5, 0.9], [5.4, 0.2, 0.0]])
    groups = VoxelGroups.of(voxel_index(points, 1.0))
    np.testing.assert_array_equal(groups.index, [[0, 0, 0], [5, 0, 0]])
    np.testing.assert_array_equal(groups.counts, [2, 2])
    np.testing.assert_allclose(groups.mean(points), [[0.2, 0.3, 0.5], [5.3, 0.1, 0.0]],
                               rtol=0, atol=1e-15)
    np.testing.assert_array_equal(groups.max(np.array([3, 1, 7, 2], np.int32)), [7, 2])
    np.testing.assert_array_equal(groups.mean(np.array([1.0, 2.0, 3.0, 4.0])), [2.0, 3.0])
    assert len(VoxelGroups.of(np.zeros((0, 3), np.int64)).mean(np.zeros((0, 3)))) == 0


def test_split_points_average_to_the_same_bits():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=3.0, size=(5000, 3)) + 1e5   # far from the origin, like UTM
    index = voxel_index(points, 0.7)
    whole = VoxelGroups.of(index)
    whole_means = whole.mean(points)
    # split by the voxel's x index (as tiles do), keeping the points' relative order
    side = index[:, 0] % 2 == 0
    parts = [VoxelGroups.of(index[m]) for m in (side, ~side)]
    means = np.concatenate([g.mean(points[m]) for g, m in zip(parts, (side, ~side))])
    keys = np.concatenate([g.index for g in parts])
    order = np.lexsort(keys.T[::-1])
    np.testing.assert_array_equal(keys[order], whole.index)
    np.testing.assert_array_equal(means[order], whole_means)   # bit for bit
