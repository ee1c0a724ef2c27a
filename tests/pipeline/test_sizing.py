"""Inference sizing: resize + crop plans, exact K updates, checked with a rendered dot."""

import cv2
import numpy as np
import pytest

from pipeline.image_io import read_image
from pipeline.scene import ImageTransform, Scene, View
from pipeline.scene.sizing import (AUTO_MAX_SIZE_PX, check_scene_sizes, describe_sizing, fit_scene,
                             plan_transform, resolve_max_size, source_camera)

K_SOURCE = np.array([[180.0, 0.0, 101.3], [0.0, 175.0, 77.9], [0.0, 0.0, 1.0]])
SOURCE_SIZE = (203, 157)
POINTS_WORLD = np.array([[0.0, 0.0, 4.0], [-1.2, 0.9, 5.0], [1.5, -1.1, 4.5], [0.7, 1.2, 6.0]])
SIGMA_PX = 4.0


def _project(K, points):
    uv = points @ K.T
    return uv[:, :2] / uv[:, 2:]


def _dot_image(path, centers_px, size):
    """Gaussian dots (integer pixel-centre convention) in an otherwise black PNG."""
    w, h = size
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    img = np.zeros((h, w))
    for u, v in centers_px:
        img += np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * SIGMA_PX ** 2))
    cv2.imwrite(str(path), np.repeat(np.round(200 * img)[..., None], 3, axis=2).astype(np.uint8))


def _centroid(gray, u, v, radius):
    y0, y1 = int(v - radius), int(v + radius) + 1
    x0, x1 = int(u - radius), int(u + radius) + 1
    patch = gray[y0:y1, x0:x1].astype(np.float64)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    return (patch * xs).sum() / patch.sum(), (patch * ys).sum() / patch.sum()


def _scene(tmp_path, size=SOURCE_SIZE):
    path = tmp_path / "dot.png"
    _dot_image(path, _project(K_SOURCE, POINTS_WORLD), size)
    view = View(name="dot", image_path=path, width=size[0], height=size[1], K=K_SOURCE,
                cam_from_world=np.eye(4))
    return Scene(root=tmp_path, layout="test", views=(view,))


@pytest.mark.parametrize("max_size", [100, 64, 203])
def test_resized_K_projects_points_onto_their_dots(tmp_path, max_size):
    view = fit_scene(_scene(tmp_path), max_size=max_size, multiple=4).views[0]
    image = read_image(view)
    assert image.shape == (view.height, view.width, 3)
    assert max(view.width, view.height) <= max_size
    assert view.width % 4 == 0 and view.height % 4 == 0
    scale = view.transform.resized_size[0] / SOURCE_SIZE[0]
    for u, v in _project(view.K, POINTS_WORLD):
        cu, cv = _centroid(image[..., 0], u, v, radius=3.5 * SIGMA_PX * scale)
        assert abs(cu - u) < 0.03 and abs(cv - v) < 0.03


def test_plan_never_upscales_and_centres_the_crop():
    t = plan_transform((203, 157), max_size=1000, multiple=4)
    assert t == ImageTransform((203, 157), (203, 157), (1, 0), (200, 156))
    t = plan_transform((1000, 750), max_size=400, multiple=8)
    assert t == ImageTransform((1000, 750), (400, 300), (0, 2), (400, 296))
    assert plan_transform((768, 576), max_size=None, multiple=4).is_identity


def test_fitting_scene_keeps_views_untouched(tmp_path):
    scene = _scene(tmp_path, size=(200, 156))
    view = fit_scene(scene, max_size=None, multiple=4).views[0]
    assert view.transform is None
    np.testing.assert_array_equal(view.K, K_SOURCE)


def test_refitting_plans_from_the_file(tmp_path):
    scene = _scene(tmp_path)
    twice = fit_scene(fit_scene(scene, max_size=64), max_size=120).views[0]
    once = fit_scene(scene, max_size=120).views[0]
    assert twice.transform == once.transform
    np.testing.assert_allclose(twice.K, once.K, rtol=1e-13, atol=1e-12)
    K, size = source_camera(twice)
    np.testing.assert_allclose(K, K_SOURCE, rtol=1e-13, atol=1e-12)
    assert size == SOURCE_SIZE


def test_check_scene_sizes_names_view_and_accepted_sizes(tmp_path):
    scene = _scene(tmp_path)
    with pytest.raises(ValueError, match=r"dot \(203x157.*multiples of 4.*at most 1600 px"):
        check_scene_sizes(scene, multiple=4, max_size=1600)
    check_scene_sizes(fit_scene(scene, max_size=100), multiple=4, max_size=100)


def test_too_small_image_is_an_error():
    with pytest.raises(ValueError, match="smaller than the size multiple 8"):
        plan_transform((30, 20), max_size=8, multiple=8)


def _views_of(tmp_path, *sizes):
    """A scene of one view per (width, height), never read (sizing only plans from the sizes)."""
    def K(w, h):
        return np.array([[0.8 * w, 0, (w - 1) / 2], [0, 0.8 * w, (h - 1) / 2], [0, 0, 1]])

    views = tuple(View(name=f"{i:08d}", image_path=tmp_path / f"{i:08d}.jpg", width=w, height=h,
                       K=K(w, h), cam_from_world=np.eye(4)) for i, (w, h) in enumerate(sizes))
    return Scene(root=tmp_path, layout="test", views=views)


def test_auto_reads_drone_photos_at_the_size_the_network_is_trained_for(tmp_path):
    scene = _views_of(tmp_path, (4000, 3000), (4000, 3000))
    fitted = fit_scene(scene, max_size="auto")
    assert {(v.width, v.height) for v in fitted.views} == {(AUTO_MAX_SIZE_PX, 576)} == {(768, 576)}
    assert resolve_max_size("auto", fitted) == 768
    np.testing.assert_allclose(fitted.views[0].K, fit_scene(scene, max_size=768).views[0].K)
    assert describe_sizing("auto", fitted) == ("scene.max_size_px auto: 4000x3000 photos resized "
                                               "to 768x576 (set scene.max_size_px to choose)")
    portrait = fit_scene(_views_of(tmp_path, (5472, 3648), (3648, 5472)), max_size="auto")
    assert [(v.width, v.height) for v in portrait.views] == [(768, 512), (512, 768)]
    assert "5472x3648 photos (1 view) resized to 768x512; 3648x5472" in describe_sizing(
        "auto", portrait)


def test_auto_reads_small_images_as_they_are(tmp_path):
    scene = _views_of(tmp_path, (128, 96), (768, 576))
    for auto, full in zip(fit_scene(scene, "auto").views, fit_scene(scene, None).views):
        assert auto.transform is full.transform is None
        np.testing.assert_array_equal(auto.K, full.K)
    assert resolve_max_size("auto", fit_scene(scene, "auto")) is None  # fingerprinted as None
    assert "128x96 photos (1 view) read at their size" in describe_sizing("auto", scene)
    cropped = fit_scene(_scene(tmp_path), "auto").views[0]         # 203x157: only the crop
    assert (cropped.width, cropped.height) == (200, 156)
    assert fit_scene(_scene(tmp_path), None).views[0].transform == cropped.transform


def test_explicit_sizes_and_none_keep_their_meaning(tmp_path):
    scene = _views_of(tmp_path, (4000, 3000))
    assert (fit_scene(scene, 1000).views[0].width, fit_scene(scene, 1000).views[0].height) == \
        (1000, 748)
    assert fit_scene(scene, None).views[0].transform is None
    assert resolve_max_size(1000, scene) == 1000 and resolve_max_size(None, scene) is None
    assert describe_sizing(1000, scene) is None and describe_sizing(None, scene) is None
