"""Orthophoto colours on an exact scene: a textured plane z = 0 under three nadir-ish cameras.

Images and depth maps are rendered analytically in numpy (ray-plane intersection, texture
evaluated at the hit point), so the expected colour of every cell is the texture itself and the
expected coverage follows from projecting the cell into each camera.
"""

from __future__ import annotations

import numpy as np
import pytest

from analytic_scene import HEIGHT, WIDTH, intrinsics, look_at
from fusion.ortho import OrthoConfig, OrthoView, estimate_view_gains, ortho_colors

UP = np.array([0.0, 0.0, 1.0])
CAMERAS = (((-7.0, 0.3, 20.0), (-6.6, 0.0, 0.0)),   # (centre, look-at target)
           ((0.0, -3.0, 20.5), (0.3, -2.8, 0.0)),
           ((7.0, 0.2, 19.5), (6.8, 0.5, 0.0)))
GRID_STEP_M = 0.25
# Occluder in camera 1: a box in front of the plane over these pixel rows / columns.
OCCLUDER_ROWS, OCCLUDER_COLS = (45, 65), (30, 70)
OCCLUDER_RGB = (250, 0, 0)


def texture(xy: np.ndarray) -> np.ndarray:
    """(N, 3) float colour (0-255) of the plane at (N, 2) points: gradients plus a smooth
    checker of 3.2 m period (16 pixels at the cameras' 0.2 m GSD)."""
    x, y = xy[:, 0], xy[:, 1]
    checker = np.sin(2 * np.pi * x / 3.2) * np.sin(2 * np.pi * y / 3.2)
    return np.stack([110 + 30 * checker + 1.0 * x,
                     100 + 25 * np.cos(2 * np.pi * (x + y) / 5.0) + 0.8 * y,
                     80 + 20 * np.sin(2 * np.pi * x / 4.1) + 10 * np.sin(2 * np.pi * y / 2.7)], 1)


def render(center, target, gain=1.0, occluder=False) -> OrthoView:
    """The exact image and depth map of the plane seen from ``center`` looking at ``target``."""
    K, T = intrinsics(), look_at(center, target)
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH]
    rays = (T[:3, :3].T @ np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(),
                                                       np.ones(xs.size)])).T
    depth = -center[2] / rays[:, 2]                # camera z of the hit, as rays have z_cam = 1
    hits = np.asarray(center) + depth[:, None] * rays
    image = np.clip(np.rint(texture(hits[:, :2]) * gain), 0, 255).reshape(HEIGHT, WIDTH, 3)
    depth = depth.reshape(HEIGHT, WIDTH)
    if occluder:
        rows, cols = slice(*OCCLUDER_ROWS), slice(*OCCLUDER_COLS)
        depth[rows, cols] *= 0.8
        image[rows, cols] = OCCLUDER_RGB
    return OrthoView(K, T, image.astype(np.uint8), depth.astype(np.float32))


def views(gains=(1.0, 1.0, 1.0), occluder=False) -> list[OrthoView]:
    return [render(c, t, g, occluder and i == 1) for i, ((c, t), g) in
            enumerate(zip(CAMERAS, gains))]


def grid_points(x_range=(-20.0, 20.0), y_range=(-10.0, 10.0), step=GRID_STEP_M) -> np.ndarray:
    xs = np.arange(x_range[0], x_range[1] + 1e-9, step)
    ys = np.arange(y_range[0], y_range[1] + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)


def project(view: OrthoView, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of world points (independent of the code under test)."""
    cam = points @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
    pix = cam @ view.K.T
    return pix[:, :2] / pix[:, 2:]


def in_image(uv: np.ndarray) -> np.ndarray:
    return ((uv[:, 0] >= 0) & (uv[:, 0] <= WIDTH - 1) & (uv[:, 1] >= 0)
            & (uv[:, 1] <= HEIGHT - 1))


def abs_error(result, points) -> np.ndarray:
    """(M, 3) |orthophoto - texture| over the covered cells."""
    seen = result.rgba[:, 3] == 255
    return np.abs(result.rgba[seen, :3].astype(float) - texture(points[seen, :2]))


@pytest.mark.parametrize("exposure_correction", [False, True])
def test_plane_texture_and_coverage_are_exact(exposure_correction):
    points, vs = grid_points(), views()
    result = ortho_colors(points, vs, UP, OrthoConfig(exposure_correction=exposure_correction))
    expected = sum(in_image(project(v, points)).astype(int) for v in vs)
    np.testing.assert_array_equal(result.num_views, expected)
    assert {1, 2, 3} <= set(np.unique(expected))  # exclusive, overlapping and triple areas
    seen = expected > 0
    assert (result.rgba[seen, 3] == 255).all()
    assert (result.rgba[~seen] == 0).all() and (result.best_view[~seen] == -1).all()
    assert (~seen).sum() > 1000 and (result.best_view[seen] >= 0).all()
    err = abs_error(result, points)
    assert err.mean() < 0.6 and err.max() < 3.0, (err.mean(), err.max())
    np.testing.assert_allclose(result.view_gain, 1.0, atol=0.005)


def test_the_most_nadir_view_is_best_below_each_camera():
    vs = views()
    below = np.array([[c[0], c[1], 0.0] for c, _ in CAMERAS])
    result = ortho_colors(below, vs, UP)
    assert (result.num_views >= 2).all()
    np.testing.assert_array_equal(result.best_view, [0, 1, 2])


def test_occluded_pixels_do_not_colour_the_plane():
    points = grid_points()
    vs = views(occluder=True)
    result = ortho_colors(points, vs, UP)
    uv = project(vs[1], points)
    (r0, r1), (c0, c1) = OCCLUDER_ROWS, OCCLUDER_COLS
    margin = 1.5  # cells whose bilinear taps straddle the occluder's edge are left out
    deep = ((uv[:, 0] > c0 + margin) & (uv[:, 0] < c1 - 1 - margin)
            & (uv[:, 1] > r0 + margin) & (uv[:, 1] < r1 - 1 - margin))
    others = sum(in_image(project(v, points)).astype(int) for v in (vs[0], vs[2]))
    assert deep.sum() > 100 and (others[deep] == 0).any() and (others[deep] > 0).any()
    np.testing.assert_array_equal(result.num_views[deep], others[deep])
    assert (result.rgba[deep & (others == 0), 3] == 0).all()
    assert (result.best_view[deep] != 1).all()
    # At the occluder's edge a cell's colour comes from its taps on the plane only: off by at
    # most a pixel of the texture's steepest gradient (12 DN / px), where red would be > 100 off.
    err = abs_error(result, points)
    assert err.max() < 15.0, err.max()
    assert err[~deep[result.rgba[:, 3] == 255]].mean() < 0.6


def ratio_to_texture(result, points) -> np.ndarray:
    """(N,) orthophoto / texture brightness (mean over channels; NaN where not covered)."""
    out = np.full(len(points), np.nan)
    seen = result.rgba[:, 3] == 255
    out[seen] = result.rgba[seen, :3].astype(float).sum(1) / texture(points[seen, :2]).sum(1)
    return out


def test_exposure_correction_removes_a_brighter_view():
    points = grid_points()
    vs = views(gains=(1.0, 1.0, 1.3))
    gains = estimate_view_gains(points, vs, UP)
    np.testing.assert_allclose(gains[2] / gains[0], 1.3, rtol=0.01)
    np.testing.assert_allclose(gains[1] / gains[0], 1.0, rtol=0.01)
    np.testing.assert_allclose(np.exp(np.log(gains).mean(0)), 1.0, rtol=1e-9)

    corrected = ratio_to_texture(ortho_colors(points, vs, UP), points)
    plain = ratio_to_texture(ortho_colors(points, vs, UP, OrthoConfig(exposure_correction=False)),
                             points)
    level = 1.3 ** (1 / 3)  # the survey's mean exposure is kept
    assert np.nanmax(np.abs(corrected - level)) < 0.02, np.nanmax(np.abs(corrected - level))
    assert np.nanmax(plain) - np.nanmin(plain) > 0.25  # the uncorrected view stands out


def profile_steps(config: OrthoConfig) -> tuple[float, float]:
    """(largest change, total range) of the brightness ratio along a line of cells crossing
    camera 2's left image border, its exposure 30 % above the others', no correction."""
    points = grid_points((-3.0, 8.0), (0.0, 0.0), 0.1)
    ratio = ratio_to_texture(ortho_colors(points, views(gains=(1.0, 1.0, 1.3)), UP, config),
                             points)
    assert not np.isnan(ratio).any()
    return float(np.abs(np.diff(ratio)).max()), float(ratio.max() - ratio.min())


def test_feathering_spreads_an_exposure_difference_without_a_seam():
    step, total = profile_steps(OrthoConfig(exposure_correction=False))
    assert total > 0.2 and step < 0.02, (step, total)
    hard_step, _ = profile_steps(OrthoConfig(exposure_correction=False, feather_px=0.0))
    assert hard_step > 0.05, hard_step  # without feathering the border is a seam


def test_chunks_and_cell_subsets_give_the_same_colours():
    points, vs = grid_points(), views(gains=(1.0, 0.9, 1.2), occluder=True)
    whole = ortho_colors(points, vs, UP)
    chunked = ortho_colors(points, vs, UP, OrthoConfig(chunk_cells=777))
    for field in ("rgba", "best_view", "num_views", "view_gain"):
        np.testing.assert_array_equal(getattr(whole, field), getattr(chunked, field))
    points = points.copy()
    points[::50, 2] = np.nan  # DSM cells without a height
    with_holes = ortho_colors(points, vs, UP, view_gain=whole.view_gain)
    holes = np.zeros(len(points), bool)
    holes[::50] = True
    assert (with_holes.rgba[holes] == 0).all() and (with_holes.best_view[holes] == -1).all()
    np.testing.assert_array_equal(with_holes.rgba[~holes], whole.rgba[~holes])
    as_tuples = [(v.K, v.cam_from_world, v.image, v.depth) for v in vs]
    from_tuples = ortho_colors(points, as_tuples, UP, view_gain=whole.view_gain)
    np.testing.assert_array_equal(from_tuples.rgba, with_holes.rgba)
    part = np.arange(0, len(points), 3)
    subset = ortho_colors(points[part], vs, UP, view_gain=whole.view_gain)
    np.testing.assert_array_equal(subset.rgba, with_holes.rgba[part])
    np.testing.assert_array_equal(subset.best_view, with_holes.best_view[part])


@pytest.mark.parametrize("field, value", [("depth_tolerance", 0.0), ("feather_px", -1.0),
                                          ("sharpness", 0.0), ("min_surface_weight", 1.5),
                                          ("nadir_power", -2.0), ("exposure_iterations", 0),
                                          ("chunk_cells", 2.5)])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"OrthoConfig.{field}"):
        OrthoConfig(**{field: value})


def test_bad_inputs_are_reported():
    view = views()[0]
    with pytest.raises(ValueError, match="points_world must be"):
        ortho_colors(np.zeros((4, 2)), [view], UP)
    with pytest.raises(ValueError, match="up must be"):
        ortho_colors(np.zeros((4, 3)), [view], np.zeros(3))
    with pytest.raises(ValueError, match="depth"):
        OrthoView(view.K, view.cam_from_world, view.image, view.depth[:-1])
    with pytest.raises(ValueError, match="uint8"):
        OrthoView(view.K, view.cam_from_world, view.image.astype(np.float32), view.depth)
    with pytest.raises(TypeError, match="OrthoConfig"):
        ortho_colors(np.zeros((4, 3)), [view], UP, {"depth_tolerance": 0.01})
    with pytest.raises(TypeError, match="views\\[0\\]"):
        ortho_colors(np.zeros((4, 3)), [view.image], UP)
    with pytest.raises(ValueError, match="view_gain"):
        ortho_colors(np.zeros((4, 3)), [view], UP, view_gain=np.ones((2, 3)))
