"""COLMAP reader: bin/txt models built with pycolmap, the +0.5 pixel shift, undistortion."""

import cv2
import numpy as np
import pycolmap
import pytest

from pipeline.scene import readers
from pipeline.image_io import read_image
from pipeline.scene.readers import detect_layout, read_scene
from pipeline.scene.view_selection import DEPTH_RANGE_MARGIN

POINTS = np.array([[0.0, 0.0, 6.0], [-2.0, 1.2, 6.5], [2.1, -1.4, 5.5], [0.2, 1.6, 7.0],
                   [-1.8, -1.5, 6.2], [2.0, 0.9, 5.8]])
CAMERAS = {  # COLMAP parameters (pixel centres at +0.5)
    1: ("PINHOLE", 120, 90, [100.0, 104.0, 60.5, 44.25]),
    2: ("SIMPLE_PINHOLE", 100, 80, [90.0, 49.5, 40.0]),
}
SIGMA_PX = 2.5


def _pose(i):
    R = cv2.Rodrigues(np.array([0.02 * i, -0.05 * i, 0.01]))[0]
    return R, np.array([0.3 * i - 0.4, 0.1 * i, 0.2])


def _dot_image(size, centers_px):
    w, h = size
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    img = sum(np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * SIGMA_PX ** 2)) for u, v in centers_px)
    return np.repeat(np.round(200 * img)[..., None], 3, axis=2).astype(np.uint8)


def _build_model(model_dir, image_dir, cameras, image_cams, fmt="bin", seen=None, names=None):
    """A model whose images observe POINTS where COLMAP projects them (keypoints in COLMAP's
    convention); image i is ``names[i]`` (default ``img{i}.png``) with dots drawn there."""
    rec = pycolmap.Reconstruction()
    for cam_id, (model, w, h, params) in cameras.items():
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(model=model, width=w, height=h, params=params, camera_id=cam_id))
    image_dir.mkdir(parents=True, exist_ok=True)
    keypoints = {}
    for i, cam_id in enumerate(image_cams):
        R, t = _pose(i)
        camera = rec.cameras[cam_id]
        uv = camera.img_from_cam(POINTS @ R.T + t)
        keypoints[i] = uv
        name = names[i] if names else f"img{i}.png"
        img = pycolmap.Image(name=name, keypoints=uv, camera_id=cam_id, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        # Dots at COLMAP pixel (u, v) sit at array coordinates (u - 0.5, v - 0.5).
        (image_dir / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(image_dir / name), _dot_image((camera.width, camera.height), uv - 0.5))
    for p, xyz in enumerate(POINTS):
        track = pycolmap.Track()
        for i in range(len(image_cams)):
            if seen is None or seen[p, i]:
                track.add_element(i + 1, p)
        rec.add_point3D(xyz, track)
    model_dir.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if fmt == "bin" else rec.write_text)(str(model_dir))
    return keypoints


def _project(view, points):
    cam = points @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
    uv = cam @ view.K.T
    return uv[:, :2] / uv[:, 2:], cam[:, 2]


@pytest.mark.parametrize("fmt", ["bin", "txt"])
@pytest.mark.parametrize("sparse", ["sparse", "sparse/0"])
def test_colmap_model_projects_points_to_colmap_pixels_minus_half(tmp_path, fmt, sparse):
    seen = np.ones((len(POINTS), 4), bool)
    seen[:, 3] = False  # image 3 is registered but observes no point
    keypoints = _build_model(tmp_path / sparse, tmp_path / "images", CAMERAS, [1, 2, 1, 2], fmt,
                             seen)
    assert detect_layout(tmp_path) == "colmap"
    scene = read_scene(tmp_path, multiple=1)
    assert scene.layout == "colmap"
    assert [v.name for v in scene.views] == ["img0", "img1", "img2", "img3"]
    np.testing.assert_array_equal(scene.sparse_points_world, POINTS)
    for i, view in enumerate(scene.views):
        uv, depth = _project(view, POINTS)
        np.testing.assert_allclose(uv, keypoints[i] - 0.5, atol=1e-9)
        assert (view.width, view.height) == CAMERAS[[1, 2, 1, 2][i]][1:3]
        assert view.image_path == tmp_path / "images" / f"img{i}.png"
        if i < 3:
            expected = np.percentile(depth, [1, 99]) * [1 - DEPTH_RANGE_MARGIN,
                                                        1 + DEPTH_RANGE_MARGIN]
            np.testing.assert_allclose([view.depth_min, view.depth_max], expected, rtol=1e-12)
            assert sorted(j for j, _ in view.neighbors) == sorted({0, 1, 2} - {i})
    assert scene.views[3].neighbors == () and scene.views[3].depth_min is None


def test_run_config_margin_sets_the_depth_ranges_and_the_fingerprint(tmp_path):
    from pipeline.config import SceneSection
    from pipeline.fingerprint import scene_fingerprint
    from pipeline.scene.readers import read_run_scene

    _build_model(tmp_path / "sparse", tmp_path / "images", CAMERAS, [1, 2, 1])
    scenes = {m: read_run_scene(tmp_path, SceneSection(max_size_px=None, size_multiple=1,
                                                       depth_range_margin=m))
              for m in (0.25, 0.1, 0.0)}
    for margin, scene in scenes.items():
        for view in scene.views:
            _, depth = _project(view, POINTS)
            expected = np.percentile(depth, [1, 99]) * [1 - margin, 1 + margin]
            np.testing.assert_allclose([view.depth_min, view.depth_max], expected, rtol=1e-12)
    assert len({scene_fingerprint(s) for s in scenes.values()}) == 3
    with pytest.raises(ValueError, match="scene.depth_range_margin"):
        SceneSection(depth_range_margin=1.0)


def test_model_folder_given_directly_with_images_beside(tmp_path):
    _build_model(tmp_path / "model", tmp_path / "images", CAMERAS, [1, 1, 2])
    scene = read_scene(tmp_path / "model", multiple=1)
    assert len(scene) == 3 and scene.views[0].image_path == tmp_path / "images" / "img0.png"


def test_images_in_subfolders_get_flattened_names(tmp_path):
    names = ["cam1/0001.png", "cam0/0001.png", "cam0/0002.png"]
    _build_model(tmp_path / "sparse", tmp_path / "images", CAMERAS, [1, 2, 2], names=names)
    scene = read_scene(tmp_path, multiple=1)
    assert [v.name for v in scene.views] == ["cam0_0001", "cam0_0002", "cam1_0001"]
    assert scene.views[2].image_path == tmp_path / "images" / "cam1" / "0001.png"


OPENCV = {1: ("OPENCV", 120, 90, [100.0, 100.0, 60.0, 45.0, -0.15, 0.01, 0.002, -0.001])}


def test_distorted_model_without_work_dir_is_an_error(tmp_path):
    _build_model(tmp_path / "sparse", tmp_path / "images", OPENCV, [1, 1])
    with pytest.raises(ValueError, match=r"1 \(OPENCV\) have lens distortion.*work_dir"):
        read_scene(tmp_path)


def test_distorted_model_is_undistorted_into_work_dir(tmp_path, monkeypatch):
    distorted_uv = _build_model(tmp_path / "scene" / "sparse", tmp_path / "scene" / "images",
                                OPENCV, [1, 1, 1])
    work = tmp_path / "run"
    scene = read_scene(tmp_path / "scene", work_dir=work, multiple=1)
    for i, view in enumerate(scene.views):
        assert view.image_path == work / "undistorted" / "images" / f"img{i}.png"
        uv, _ = _project(view, POINTS)
        image = read_image(view)[..., 0].astype(np.float64)
        for (u, v), (du, dv) in zip(uv, distorted_uv[i] - 0.5):
            assert np.hypot(u - du, v - dv) > 0.5  # the distortion really moved this point
            ys, xs = np.mgrid[int(v) - 6:int(v) + 8, int(u) - 6:int(u) + 8]
            patch = image[ys, xs]
            cu, cv = (patch * xs).sum() / patch.sum(), (patch * ys).sum() / patch.sum()
            assert abs(cu - u) < 0.1 and abs(cv - v) < 0.1

    def fail(*args, **kwargs):
        raise AssertionError("undistorted again")

    monkeypatch.setattr(readers.colmap.pycolmap, "undistort_images", fail)
    again = read_scene(tmp_path / "scene", work_dir=work, multiple=1)  # reuses the first result
    np.testing.assert_array_equal(again.views[0].K, scene.views[0].K)
