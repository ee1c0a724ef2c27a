"""Ground frame recovery from synthetic camera rigs with a known, tilted up axis."""

import numpy as np
import pytest

from tiling.ground import GroundFrame, estimate_up, ground_bounds, ground_frame_from_cameras

UP = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])


def _basis(up):
    """Two horizontal unit vectors completing ``up`` to a right-handed frame."""
    a = np.cross(up, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(up, a)


def _camera(centre, forward, right):
    """cam_from_world of a camera at ``centre`` looking along ``forward`` with image x = ``right``."""
    z = forward / np.linalg.norm(forward)
    x = right - (right @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    return T


def _grid_rig(rng, tilt_deg=0.0, rows=4, cols=5, spacing=30.0, height=120.0):
    """Cameras on a horizontal grid at ``height`` above a ground point, random yaw, tilted off nadir."""
    a, b = _basis(UP)
    ground0 = np.array([500.0, -200.0, 40.0])
    cams = []
    for i in range(rows):
        for j in range(cols):
            centre = ground0 + i * spacing * a + j * spacing * b + height * UP
            yaw = rng.uniform(0, 2 * np.pi)
            heading = np.cos(yaw) * a + np.sin(yaw) * b
            t = np.radians(tilt_deg)
            forward = -np.cos(t) * UP + np.sin(t) * heading
            cams.append(_camera(centre, forward, np.cross(heading, UP)))
    return np.stack(cams), ground0


def test_grid_of_nadir_cameras_recovers_tilted_up():
    cams, ground0 = _grid_rig(np.random.default_rng(0))
    frame = ground_frame_from_cameras(cams)
    np.testing.assert_allclose(frame.up_world, UP, atol=1e-9)
    R = frame.ground_from_world
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # cameras above the ground, all at the same height; u and v horizontal
    centres = np.stack([-c[:3, :3].T @ c[:3, 3] for c in cams])
    w_cam = frame.to_ground(centres)[:, 2]
    assert frame.to_ground(ground0)[2] < w_cam.min()
    np.testing.assert_allclose(w_cam, w_cam[0], atol=1e-9)


def test_oblique_cameras_on_a_grid_still_give_the_plane_normal():
    cams, _ = _grid_rig(np.random.default_rng(1), tilt_deg=35.0)
    np.testing.assert_allclose(estimate_up(cams), UP, atol=1e-9)


def test_single_strip_with_forward_tilt_recovers_up():
    a, _ = _basis(UP)
    tilt = np.radians(20.0)
    forward = -np.cos(tilt) * UP + np.sin(tilt) * a  # tilted along the flight line
    cams = np.stack([_camera(k * 25.0 * a + 100.0 * UP, forward, np.cross(a, UP)) for k in range(8)])
    np.testing.assert_allclose(estimate_up(cams, "auto"), UP, atol=1e-9)
    # the plain mean viewing direction keeps the 20 degree tilt
    angle = np.degrees(np.arccos(estimate_up(cams, "view_direction") @ UP))
    assert angle == pytest.approx(20.0, abs=1e-6)


def test_single_camera_and_image_up():
    cams, _ = _grid_rig(np.random.default_rng(2), rows=1, cols=1)
    np.testing.assert_allclose(estimate_up(cams), UP, atol=1e-12)
    a, b = _basis(UP)
    # upright cameras on a circle, looking horizontally at its centre (an orbit)
    radial = [np.cos(t) * a + np.sin(t) * b for t in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    ring = [_camera(10 * r, -r, np.cross(-r, UP)) for r in radial]
    np.testing.assert_allclose(estimate_up(np.stack(ring), "image_up"), UP, atol=1e-12)
    with pytest.raises(ValueError, match="opposing"):
        estimate_up(np.stack(ring), "view_direction")


def test_round_trip_serialisation_and_bounds():
    cams, _ = _grid_rig(np.random.default_rng(3))
    frame = ground_frame_from_cameras(cams)
    pts = np.random.default_rng(4).normal(size=(50, 3)) * 40
    np.testing.assert_allclose(frame.to_world(frame.to_ground(pts)), pts, atol=1e-10)
    again = GroundFrame.from_dict(frame.to_dict())
    np.testing.assert_array_equal(again.to_ground(pts), frame.to_ground(pts))
    uv = frame.to_ground(pts)[:, :2]
    np.testing.assert_array_equal(ground_bounds(frame, pts), [*uv.min(0), *uv.max(0)])
    assert np.isnan(ground_bounds(frame, np.full((3, 3), np.nan))).all()
    with pytest.raises(ValueError, match="rotation"):
        GroundFrame(np.diag([1.0, 1.0, -1.0]), np.zeros(3))


def test_a_point_maps_to_the_same_bits_in_any_batch():
    """Tile membership and bounds are decided on ground coordinates computed in batches of
    different sizes (a view, a tile, a chunk of the merged cloud): each point must get the same
    bits whichever batch it is in, and agree with the rotation to rounding."""
    cams, _ = _grid_rig(np.random.default_rng(5))
    frame = ground_frame_from_cameras(cams)
    pts = np.random.default_rng(6).normal(size=(1000, 3)) * 1e4
    whole = frame.to_ground(pts)
    np.testing.assert_array_equal(np.concatenate([frame.to_ground(pts[:7]),
                                                  frame.to_ground(pts[7:])]), whole)
    np.testing.assert_array_equal(np.stack([frame.to_ground(p) for p in pts[:20]]), whole[:20])
    np.testing.assert_array_equal(frame.to_ground(pts.reshape(10, 100, 3)).reshape(-1, 3), whole)
    expected = (pts - frame.origin_world) @ frame.ground_from_world.T
    np.testing.assert_allclose(whole, expected, rtol=0, atol=1e-9)
