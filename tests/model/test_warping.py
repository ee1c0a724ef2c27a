"""Homography warping against an exact textured plane seen by two cameras."""

import math

import pytest
import torch

from model.warping import HomographyWarper, relative_homography

H, W = 48, 64
FOCAL = 60.0


def _intrinsics():
    return torch.tensor([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1]],
                        dtype=torch.float64)


def _pose(yaw_deg, t):
    a = math.radians(yaw_deg)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]],
                             dtype=torch.float64)
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def _texture(X, Y):
    """Smooth 3-channel pattern on the plane (band-limited: bilinear error stays small)."""
    return torch.stack([torch.sin(3.1 * X) * torch.cos(2.3 * Y), torch.sin(1.7 * X + 2.9 * Y),
                        torch.cos(2.2 * X - 1.3 * Y)])


def _render_plane(K, cam_from_world, depth_world):
    """Image (3, H, W) of the plane z_world = depth_world (the world is the reference camera)."""
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    rays_cam = torch.linalg.inv(K) @ torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)
    world_from_cam = torch.linalg.inv(cam_from_world)
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3:]
    rays_world = R @ rays_cam
    s = (depth_world - c[2]) / rays_world[2]
    X = c + rays_world * s
    return _texture(X[0], X[1]).reshape(3, H, W)


@pytest.fixture
def rig():
    K = _intrinsics()
    T_ref = torch.eye(4, dtype=torch.float64)
    T_src = _pose(6.0, [-0.35, 0.08, 0.05])
    return torch.stack([K, K])[None], torch.stack([T_ref, T_src])[None]


def test_warp_at_true_depth_reproduces_reference(rig):
    K, T = rig
    depth = 4.0
    ref = _render_plane(K[0, 0], T[0, 0], depth)
    src = _render_plane(K[0, 1], T[0, 1], depth)
    warper = HomographyWarper(K, T, H, W, dtype=torch.float64)
    grid = warper.sample_grid(torch.tensor([depth], dtype=torch.float64))
    inside = (grid.abs() <= 1).all(dim=-1)[0, 0]
    assert inside.float().mean() > 0.6
    warped = warper(src[None, None], torch.tensor([depth], dtype=torch.float64))[0, 0]
    err = (warped - ref).abs()[:, inside]
    assert err.max() < 0.05          # interpolation error of a band-limited texture
    for wrong in (3.4, 4.7):
        wrong_warp = warper(src[None, None], torch.tensor([wrong], dtype=torch.float64))[0, 0]
        assert (wrong_warp - ref).abs()[:, inside].mean() > 10 * err.mean()


def test_per_pixel_depth_equals_plane_depth(rig):
    K, T = rig
    warper = HomographyWarper(K, T, H, W, dtype=torch.float64)
    plane = warper.sample_grid(torch.tensor([2.5], dtype=torch.float64))
    per_pixel = warper.sample_grid(torch.full((1, H, W), 2.5, dtype=torch.float64))
    assert torch.allclose(plane, per_pixel)


def test_relative_homography_maps_reference_pixel_exactly(rig):
    K, T = rig
    M, t = relative_homography(K, T)
    x, y, d = 13.0, 31.0, 3.3
    X_ref = d * torch.linalg.inv(K[0, 0]) @ torch.tensor([x, y, 1.0], dtype=torch.float64)
    X_src = T[0, 1, :3, :3] @ X_ref + T[0, 1, :3, 3]
    expected = K[0, 1] @ X_src
    got = M[0, 0] @ torch.tensor([x, y, 1.0], dtype=torch.float64) * d + t[0, 0]
    assert torch.allclose(got, expected, atol=1e-10)


def test_points_behind_the_source_camera_sample_zero():
    K = _intrinsics()
    T_src = _pose(180.0, [0.0, 0.0, 0.0])   # looks backwards
    warper = HomographyWarper(torch.stack([K, K])[None], torch.stack([torch.eye(4, dtype=torch.float64),
                                                                       T_src])[None], H, W,
                              dtype=torch.float64)
    src = torch.ones(1, 1, 2, H, W, dtype=torch.float64)
    assert warper(src, torch.tensor([3.0], dtype=torch.float64)).abs().max() == 0


def test_warp_gradcheck_float64():
    h, w = 4, 5
    K = torch.tensor([[4.0, 0, 2], [0, 4.0, 1.5], [0, 0, 1]], dtype=torch.float64)
    T_src = _pose(2.0, [-0.05, 0.01, 0.0])
    warper = HomographyWarper(torch.stack([K, K])[None],
                              torch.stack([torch.eye(4, dtype=torch.float64), T_src])[None], h, w,
                              dtype=torch.float64)
    src = torch.rand(1, 1, 2, h, w, dtype=torch.float64, requires_grad=True)
    depth = torch.tensor([2.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s, d: warper(s, d), (src, depth), atol=1e-6)
