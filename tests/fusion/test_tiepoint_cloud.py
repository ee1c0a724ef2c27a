"""Precision of a fused cloud near tie points, on an exact slanted plane with injected outliers."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.tiepoint_cloud import cloud_precision_at_tiepoints, local_planes

NORMAL = np.array([-0.1, -0.05, 1.0]) / np.linalg.norm([-0.1, -0.05, 1.0])   # z = 0.1x + 0.05y
TAU = 0.2


def on_plane(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, 0.1 * xy[:, 0] + 0.05 * xy[:, 1]])


def tie_grid() -> np.ndarray:
    rng = np.random.default_rng(0)
    xy = np.stack(np.meshgrid(np.arange(10.0), np.arange(8.0)), -1).reshape(-1, 2)
    return on_plane(xy + rng.uniform(-0.2, 0.2, xy.shape))


def cluster(ties: np.ndarray, normal_offsets: list[float]) -> np.ndarray:
    """Points 0.1 m from each tie point along the plane, each moved by one of the offsets
    along the normal."""
    along = np.cross(NORMAL, [0.0, 0.0, 1.0]) if abs(NORMAL[2]) < 1 else np.array([1.0, 0, 0])
    along = 0.1 * along / np.linalg.norm(along)
    return np.concatenate([ties + along + h * NORMAL for h in normal_offsets])


def test_local_planes_recover_the_plane_normal():
    normals, origins = local_planes(tie_grid())
    assert np.allclose(np.abs(normals @ NORMAL), 1.0, atol=1e-9)
    assert np.allclose(((origins - tie_grid()) @ NORMAL), 0.0, atol=1e-9)


def test_outliers_off_the_surface_lower_the_precision_by_their_share():
    ties = tie_grid()
    # per tie point 4 points on the surface, one 0.5 m off it (an outlier at tau = 0.2)
    cloud = cluster(ties, [0.0, 0.05, -0.1, 0.15, 0.5])
    found = cloud_precision_at_tiepoints(cloud, ties, TAU)
    assert found["num_near"] == 5 * len(ties)
    assert found["num_tie_points_near"] == len(ties)
    assert found["precision"] == pytest.approx(0.8)
    clean = cloud_precision_at_tiepoints(cluster(ties, [0.0, 0.05, -0.1, 0.15]), ties, TAU)
    assert clean["precision"] == 1.0


def test_points_far_along_the_surface_are_not_near_any_tie_point():
    ties = tie_grid()
    far = on_plane(np.array([[4.5, 3.5], [20.0, 20.0]])) + np.array([0, 0, 3.0])
    found = cloud_precision_at_tiepoints(far, ties, TAU)
    assert found["num_near"] == 0 and np.isnan(found["precision"])
