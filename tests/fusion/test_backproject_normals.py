"""Back-projection and depth-map normals against hand-computed and analytic geometry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from analytic_scene import HEIGHT, WIDTH, intrinsics, look_at, surface_distance
from fusion.backproject import backproject, concat_view_points, view_points
from fusion.consistency import FilterResult
from fusion.normals import normals_from_depth


def test_backproject_hand_computed_pixels():
    K = np.array([[50.0, 0, 10.0], [0, 50.0, 8.0], [0, 0, 1]])
    # Camera at (1, 2, 3) looking along world +x (camera z = world x, camera x = world -y,
    # camera y = world -z).
    R = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ np.array([1.0, 2, 3])
    depth = torch.zeros(16, 20, dtype=torch.float32)
    depth[8, 10] = 4.0      # principal point: 4 m straight ahead
    depth[8, 15] = 2.0      # 5 px right: camera x = 5 / 50 * 2 = 0.2 -> world y - 0.2
    depth[3, 10] = 10.0     # 5 px up: camera y = -1 -> world z + 1
    colors = torch.zeros(16, 20, 3, dtype=torch.uint8)
    colors[3, 10] = torch.tensor([1, 2, 3], dtype=torch.uint8)
    points, point_colors, index = backproject(depth, None, K, T, colors)
    assert index.tolist() == [3 * 20 + 10, 8 * 20 + 10, 8 * 20 + 15]
    expected = np.array([[11.0, 2, 4], [5.0, 2, 3], [3.0, 1.8, 3]])
    assert points.dtype == torch.float64
    np.testing.assert_allclose(points.numpy(), expected, atol=1e-6)
    assert point_colors[0].tolist() == [1, 2, 3]
    mask = torch.zeros(16, 20, dtype=torch.bool)
    mask[8] = True      # row 8 only; pixels without depth are skipped even in the mask
    points, none, index = backproject(depth, mask, K, T)
    assert none is None and index.tolist() == [8 * 20 + 10, 8 * 20 + 15]


def test_backprojected_ground_truth_lies_on_the_surfaces(analytic_scene):
    for v in range(len(analytic_scene.depth)):
        depth = torch.from_numpy(analytic_scene.depth[v])
        points, colors, index = backproject(depth, None, analytic_scene.K[v],
                                            analytic_scene.cam_from_world[v],
                                            torch.from_numpy(analytic_scene.colors[v]))
        assert len(points) == HEIGHT * WIDTH
        assert surface_distance(points.numpy()).max() < 1e-9
        np.testing.assert_array_equal(colors.numpy(),
                                      analytic_scene.colors[v].reshape(-1, 3)[index.numpy()])


def tilted_plane_depth(normal_world, offset, T, K):
    """Depth map of the plane n . X = offset seen by camera T."""
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    rays_cam = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    R, t = T[:3, :3], T[:3, 3]
    centre = -R.T @ t
    n_cam = R @ normal_world
    # X_world = centre + d R^T ray  ->  n . centre + d (R n) . ray = offset
    depth = (offset - normal_world @ centre) / (n_cam @ rays_cam)
    return depth.reshape(HEIGHT, WIDTH)


@pytest.mark.parametrize("stride", [1, 3])
def test_normals_of_a_tilted_plane(stride):
    K = intrinsics()
    T = look_at((2.0, -3.0, 15.0), (0.0, 0.0, 0.0))
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    depth = torch.from_numpy(tilted_plane_depth(n, 0.5, T, K))
    normals = normals_from_depth(depth, K, stride_px=stride)
    expected = T[:3, :3] @ n                  # n points up, towards the camera at z = 15
    np.testing.assert_allclose(normals.numpy().reshape(-1, 3),
                               np.tile(expected, (HEIGHT * WIDTH, 1)), atol=1e-9)


def test_normals_stay_exact_up_to_a_depth_step():
    # A tilted plane with a 20 % step cut into it: the band of columns 30..59 is raised.
    K = intrinsics()
    T = look_at((2.0, -3.0, 15.0), (0.0, 0.0, 0.0))
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    low = tilted_plane_depth(n, 0.0, T, K)
    high = tilted_plane_depth(n, 3.0, T, K)
    depth = low.copy()
    depth[:, 30:60] = high[:, 30:60]
    normals = normals_from_depth(torch.from_numpy(depth), K).numpy()
    np.testing.assert_allclose(normals.reshape(-1, 3),
                               np.tile(T[:3, :3] @ n, (HEIGHT * WIDTH, 1)), atol=1e-9)


def test_normals_of_the_analytic_scene(analytic_scene):
    for v in range(len(analytic_scene.depth)):
        depth = analytic_scene.depth[v]
        normals = normals_from_depth(torch.from_numpy(depth), analytic_scene.K[v]).numpy()
        expected = analytic_scene.normal_world[v] @ analytic_scene.cam_from_world[v, :3, :3].T
        exact = np.linalg.norm(normals - expected, axis=-1) < 1e-6
        # Wrong only on faces foreshortened to one or two pixels and at creases, where the
        # neighbour across the crease is closer in depth than the one on the same face.
        assert exact.mean() > 0.985, f"view {v}"


def test_normals_are_zero_without_depth():
    K = intrinsics()
    depth = torch.full((HEIGHT, WIDTH), 10.0, dtype=torch.float64)
    depth[:, 40] = 0.0
    depth[20, :] = float("nan")
    depth[50, 60] = 0.0
    normals = normals_from_depth(depth, K)
    assert bool((normals[:, 40] == 0).all()) and bool((normals[20] == 0).all())
    assert bool((normals[50, 60] == 0).all())
    # Neighbours of the holes use their other side and stay exact (fronto-parallel: -z).
    np.testing.assert_allclose(normals[21, 41].numpy(), [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(normals[50, 61].numpy(), [0, 0, -1], atol=1e-12)


def test_view_points_carry_confidences_and_world_normals(analytic_scene):
    v = 0
    depth = torch.from_numpy(analytic_scene.depth[v])
    mask = torch.zeros_like(depth, dtype=torch.bool)
    mask[10:20, 5:15] = True
    c_geo = torch.arange(HEIGHT * WIDTH, dtype=torch.float64).reshape(HEIGHT, WIDTH)
    count = (c_geo % 5).to(torch.int32)
    result = FilterResult(mask=mask, fused_depth=torch.where(mask, depth, 0.0), c_geo=c_geo,
                          num_consistent=count)
    part = view_points(result, analytic_scene.K[v], analytic_scene.cam_from_world[v],
                       torch.from_numpy(analytic_scene.colors[v]), with_normals=True, view_index=3)
    assert len(part) == 100
    index = part.pixel_index.numpy()
    np.testing.assert_array_equal(part.c_geo.numpy(), c_geo.reshape(-1).numpy()[index])
    np.testing.assert_array_equal(part.num_consistent.numpy(), count.reshape(-1).numpy()[index])
    assert set(part.view_index.tolist()) == {3}
    assert set(analytic_scene.face_id[v][10:20, 5:15].ravel()) == {0}   # all on the ground
    np.testing.assert_allclose(part.normals.numpy(), np.tile([0.0, 0, 1], (100, 1)), atol=1e-6)
    both = concat_view_points([part, part])
    assert len(both) == 200 and both.normals.shape == (200, 3)
