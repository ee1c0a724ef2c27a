"""The lens refinement after mapping (``pipeline.sfm.lens``): widening keeps the projection,
the final adjustment recovers a decentred lens that the mapper's SIMPLE_RADIAL could not hold,
and an implausible refinement leaves the mapped model as it was."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.pycolmap_import import pycolmap
from pipeline.sfm.lens import refine_lens, widened_params

WIDTH, HEIGHT = 800, 600
TRUE_LENS = [610.0, 610.0, 414.0, 309.0, -0.03, 0.01, 0.003, 0.006]
"""OPENCV: fx, fy, cx, cy (14 and 9 px off the centre), k1, k2, p1, p2 (caliterra's kind)."""


def _block(lens=TRUE_LENS, seed: int = 0, noise_px: float = 0.3) -> pycolmap.Reconstruction:
    """A 4 x 4 block (60 m up, 20 m apart; strips flown both ways, each camera pitched and
    rolled by up to 8 degrees, as a small drone does) over hilly ground (+-15 m), observed through ``lens`` (OPENCV) with Gaussian image noise, and mapped, as the
    incremental mapper leaves it, with one SIMPLE_RADIAL camera: focal from the truth, the
    principal point at the centre, no distortion."""
    rng = np.random.default_rng(seed)
    truth = pycolmap.Camera(model="OPENCV", width=WIDTH, height=HEIGHT, params=lens,
                            camera_id=1)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="SIMPLE_RADIAL", width=WIDTH, height=HEIGHT,
        params=[610.0, WIDTH / 2, HEIGHT / 2, 0.0], camera_id=1))
    ground = rng.uniform(-40, 100, (3000, 2))
    points = np.column_stack([ground, 15 * np.sin(ground[:, 0] / 15) * np.cos(ground[:, 1] / 20)])
    poses, seen = [], []
    for k, (x, y) in enumerate((x, y) for x in range(0, 80, 20) for y in range(0, 80, 20)):
        yaw = np.pi * (x // 20 % 2) + rng.uniform(-0.1, 0.1)
        down = np.diag([1.0, -1.0, -1.0])                    # camera z looks along world -z
        R = _rotation(2, yaw) @ down @ _rotation(0, rng.uniform(-0.14, 0.14)) @ \
            _rotation(1, rng.uniform(-0.14, 0.14))
        t = -R @ np.array([x, y, 60.0])
        cam = points @ R.T + t
        pixels = truth.img_from_cam(cam)
        inside = (pixels[:, 0] > 0) & (pixels[:, 0] < WIDTH) & (pixels[:, 1] > 0) & \
            (pixels[:, 1] < HEIGHT)
        keypoints = pixels[inside] + rng.normal(0, noise_px, (inside.sum(), 2))
        image = pycolmap.Image(name=f"{k:02d}.jpg", keypoints=keypoints, camera_id=1,
                               image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        poses.append((R, t))
        seen.append(np.flatnonzero(inside))
    for p in range(len(points)):
        track = pycolmap.Track()
        for j, idx in enumerate(seen):
            hit = np.searchsorted(idx, p)
            if hit < len(idx) and idx[hit] == p:
                track.add_element(j + 1, int(hit))
        if track.length() >= 2:
            rec.add_point3D(points[p] + rng.normal(0, 0.05, 3), track)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    pycolmap.bundle_adjustment(rec, options)        # the mapped model's own best fit
    return rec


def _rotation(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


@pytest.fixture(scope="module")
def block():
    return _block()


@pytest.mark.parametrize("source,params", [
    ("SIMPLE_PINHOLE", [500.0, 320.0, 240.0]),
    ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, -0.02]),
    ("RADIAL", [500.0, 321.0, 239.0, -0.02, 0.004]),
    ("PINHOLE", [500.0, 502.0, 320.0, 240.0]),
])
def test_widening_keeps_the_projection(source, params):
    camera = pycolmap.Camera(model=source, width=640, height=480, params=params, camera_id=3)
    wide = pycolmap.Camera(model="OPENCV", width=640, height=480,
                           params=widened_params(camera, "OPENCV"), camera_id=3)
    rays = np.random.default_rng(1).uniform([-0.6, -0.45, 1.0], [0.6, 0.45, 1.0], (200, 3))
    assert np.abs(wide.img_from_cam(rays) - camera.img_from_cam(rays)).max() < 1e-9


def test_widening_refuses_a_fisheye():
    camera = pycolmap.Camera(model="OPENCV_FISHEYE", width=640, height=480,
                             params=[500.0, 500.0, 320.0, 240.0, 0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="OPENCV_FISHEYE"):
        widened_params(camera, "OPENCV")


def test_the_final_adjustment_recovers_a_decentred_lens(block):
    before = block.compute_mean_reprojection_error()
    refined, record = refine_lens(block, "OPENCV", principal_point=True)
    assert record.kept and refined is not block
    fx, fy, cx, cy, k1, k2, p1, p2 = refined.cameras[1].params
    # the mapper's camera is left as it was; the refined one is the true lens
    assert block.cameras[1].model.name == "SIMPLE_RADIAL"
    assert abs(cx - TRUE_LENS[2]) < 2.0 and abs(cy - TRUE_LENS[3]) < 2.0
    assert abs(p1 - TRUE_LENS[6]) < 5e-4 and abs(p2 - TRUE_LENS[7]) < 5e-4
    assert abs(k1 - TRUE_LENS[4]) < 5e-3 and abs(fx / fy - 1) < 1e-3
    # the residual falls to the image noise (0.3 px per axis, less what the points' own
    # positions absorb); the mapped SIMPLE_RADIAL camera leaves 0.54 px
    after = refined.compute_mean_reprojection_error()
    assert record.reprojection_px == pytest.approx((before, after))
    assert after < 0.32 and before > 0.45


def test_without_the_principal_point_the_lens_stays_centred(block):
    refined, record = refine_lens(block, "OPENCV", principal_point=False)
    camera = refined.cameras[1]
    assert (camera.principal_point_x, camera.principal_point_y) == (WIDTH / 2, HEIGHT / 2)
    assert record.reprojection_px[1] < record.reprojection_px[0]


def test_an_implausible_lens_leaves_the_mapped_model(caplog):
    # a principal point 20% of the width off the centre is no photo's camera (a cropped or
    # mislabelled image): the refinement finds it, and hands the mapped model back untouched
    skewed = _block(lens=[610.0, 610.0, 560.0, 309.0, -0.03, 0.01, 0.003, 0.006], seed=2)
    points = {i: p.xyz.copy() for i, p in skewed.points3D.items()}
    refined, record = refine_lens(skewed, "OPENCV", principal_point=True)
    assert not record.kept and refined is skewed
    assert record.refined[0]["params"][2] == pytest.approx(560.0, abs=5.0)
    assert skewed.cameras[1].model.name == "SIMPLE_RADIAL"
    assert "principal point" in record.reason and "mapped cameras are kept" in record.reason
    assert "not kept" in caplog.text
    assert all(np.array_equal(skewed.points3D[i].xyz, xyz) for i, xyz in points.items())


def test_a_lens_model_that_cannot_be_widened_is_refused_up_front():
    from pipeline.sfm import SfmOptions

    with pytest.raises(ValueError, match="refine_camera_model.*OPENCV_FISHEYE"):
        SfmOptions(refine_camera_model="OPENCV_FISHEYE")
    assert SfmOptions(refine_camera_model=None).refine_camera_model is None
