"""The written synthetic scene: layout, exact geometry, appearance, view selection, GT points."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from pipeline.io.mvsnet_cam import read_cam_file, read_pair_file
from pipeline.io.pfm import read_pfm
from pipeline.scene.readers import read_scene
from pipeline.synth import SynthConfig, make_scene, render_views, synthesize_scene
from pipeline.synth.materials import LABEL

SIZE = (96, 72)
# A small built-up scene: buildings and trees in view, small texture tiles for speed.
TOWN = SynthConfig(texture_tile_px=256, building_occupancy=(0.6, 0.9), urban_share=(0.7, 1.0),
                   tree_density_per_ha=(30.0, 60.0))
# Flat empty ground at z = 0, faint noise, exposure differences only in the gain.
FLAT = SynthConfig(texture_tile_px=256, terrain_relief_m=(0.0, 0.0), building_occupancy=(0.0, 0.0),
                   tree_density_per_ha=(0.0, 0.0), noise_std_dn=(0.5, 0.5),
                   white_balance_jitter=(0.0, 0.0), exposure_jitter=(0.05, 0.05),
                   oblique_share=(0.34, 0.34))


class Written:
    """A scene folder read back with the plain file readers."""

    def __init__(self, root):
        self.root = root
        self.num = len(list((root / "blended_images").glob("*.jpg")))
        self.cams = [read_cam_file(root / "cams" / f"{i:08d}_cam.txt") for i in range(self.num)]
        self.depths = [read_pfm(root / "rendered_depth_maps" / f"{i:08d}.pfm")
                       for i in range(self.num)]
        self.images = [cv2.imread(str(root / "blended_images" / f"{i:08d}.jpg"))[..., ::-1]
                       for i in range(self.num)]
        self.pairs = read_pair_file(root / "cams" / "pair.txt")
        self.meta = json.loads((root / "synth_meta.json").read_text())


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    return Written(synthesize_scene(tmp_path_factory.mktemp("town"), 8, SIZE, 3, TOWN))


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    return Written(synthesize_scene(tmp_path_factory.mktemp("flat"), 6, SIZE, 5, FLAT))


def pixel_grid(height, width):
    ys, xs = np.mgrid[0:height, 0:width]
    return np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]).astype(np.float64)  # (3, N)


def transfer(cam_i, depth_i, cam_j):
    """Pixels of view i (all, with depth_i) projected into view j: (u, v, z_j), each (H * W,)."""
    pix = pixel_grid(*depth_i.shape)
    cam_pts = np.linalg.inv(cam_i.K) @ pix * depth_i.ravel().astype(np.float64)
    world = np.linalg.inv(cam_i.cam_from_world) @ np.vstack([cam_pts, np.ones(pix.shape[1])])
    in_j = (cam_j.cam_from_world @ world)[:3]
    proj = cam_j.K @ in_j
    return proj[0] / proj[2], proj[1] / proj[2], in_j[2]


def test_scene_reads_back_as_blendedmvs_with_the_generated_cameras(town):
    scene = read_scene(town.root, multiple=1)
    expected = make_scene(8, SIZE, 3, TOWN).cameras
    assert scene.layout == "blendedmvs" and len(scene) == 8
    for view, cam in zip(scene.views, expected):
        assert (view.width, view.height) == SIZE
        np.testing.assert_allclose(view.K, cam.K, rtol=1e-9)
        np.testing.assert_allclose(view.cam_from_world, cam.cam_from_world, rtol=1e-8, atol=1e-8)
        assert view.depth_gt_path is not None and view.depth_gt_path.is_file()
        assert 0 < view.depth_min < view.depth_max
        assert len(view.neighbors) >= 1
    for i, cam in enumerate(town.cams):
        assert cam.depth_num == 192
        assert town.depths[i].shape == (SIZE[1], SIZE[0])
        assert town.images[i].shape == (SIZE[1], SIZE[0], 3)


def test_depth_range_holds_every_surface_pixel(town):
    for cam, depth in zip(town.cams, town.depths):
        valid = depth[depth > 0]
        assert valid.size > 0.95 * depth.size  # the world extends beyond every view
        assert cam.depth_min <= valid.min() and valid.max() <= cam.depth_max
        assert cam.depth_max < 1.5 * valid.max()


def test_depth_maps_and_cameras_agree_between_views(town):
    """Back-projected depth lands where the neighbour's depth says so (1 / depth interpolates
    exactly on planes)."""
    height, width = town.depths[0].shape
    for i in range(town.num):
        j = town.pairs[i][0][0]
        u, v, z = transfer(town.cams[i], town.depths[i], town.cams[j])
        ok = (town.depths[i].ravel() > 0) & (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1)
        u, v, z = u[ok], v[ok], z[ok]
        x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
        fx, fy = u - x0, v - y0
        dj = town.depths[j]
        corners = [dj[y0, x0], dj[y0, x0 + 1], dj[y0 + 1, x0], dj[y0 + 1, x0 + 1]]
        valid = np.all([c > 0 for c in corners], axis=0)
        inv = [1.0 / np.where(c > 0, c, 1.0).astype(np.float64) for c in corners]
        planar = np.abs(inv[0] + inv[3] - inv[1] - inv[2]) < 1e-7
        interp = (inv[0] * (1 - fx) * (1 - fy) + inv[1] * fx * (1 - fy)
                  + inv[2] * (1 - fx) * fy + inv[3] * fx * fy)
        rel = np.abs(1.0 / interp - z) / z
        use = valid & planar
        assert use.sum() > 200
        assert np.mean(rel[use] < 1e-4) > 0.8, f"views {i} -> {j}"
        assert np.median(rel[use]) < 1e-5


def test_flat_ground_has_the_analytic_depth_in_every_view(flat):
    """Ground z = 0: depth of pixel (x, y) is -c_z / r_z with r = R^T K^-1 (x, y, 1)."""
    assert {v["kind"] for v in flat.meta["views"]} == {"nadir", "oblique"}
    for cam, depth in zip(flat.cams, flat.depths):
        R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
        center = -R.T @ t
        rays = R.T @ np.linalg.inv(cam.K) @ pixel_grid(*depth.shape)
        expected = -center[2] / rays[2]
        np.testing.assert_allclose(depth.ravel(), expected, rtol=2e-6)


def test_images_are_textured_consistently_and_exposure_differs_slightly(flat):
    height, width = flat.depths[0].shape
    gains = [v["gain"] for v in flat.meta["views"]]
    log_ratios = []
    for i in range(flat.num):
        grey = flat.images[i].astype(np.float32).mean(axis=2)
        assert np.mean(np.diff(grey, axis=1) ** 2) > 15.0  # noise alone gives ~0.5
        j = flat.pairs[i][0][0]
        u, v, _ = transfer(flat.cams[i], flat.depths[i], flat.cams[j])
        ok = ((u > 1) & (u < width - 2) & (v > 1) & (v < height - 2)).reshape(height, width)
        grey_j = flat.images[j].astype(np.float32).mean(axis=2)
        warped = cv2.remap(grey_j, u.reshape(height, width).astype(np.float32),
                           v.reshape(height, width).astype(np.float32), cv2.INTER_LINEAR)
        assert ok.mean() > 0.3

        def detail(g):
            return g - cv2.GaussianBlur(g, (0, 0), 2.0)

        assert np.corrcoef(detail(grey)[ok], detail(warped)[ok])[0, 1] > 0.5, f"views {i}, {j}"
        measured = np.log(warped[ok].mean() / grey[ok].mean())
        # Gain applies in linear light; the image is gamma 1/2.2.
        assert measured == pytest.approx(np.log(gains[j] / gains[i]) / 2.2, abs=0.003)
        log_ratios.append(measured)
    assert max(abs(r) for r in log_ratios) > 0.005
    assert max(abs(r) for r in log_ratios) < 0.2


def test_pair_neighbours_see_the_same_surface(town):
    height, width = town.depths[0].shape
    for i in range(town.num):
        srcs = town.pairs[i]
        assert 1 <= len(srcs) <= 7 and all(j != i for j, _ in srcs)
        scores = [s for _, s in srcs]
        assert scores == sorted(scores, reverse=True) and scores[-1] > 0
        j = srcs[0][0]
        u, v, z = transfer(town.cams[i], town.depths[i], town.cams[j])
        col, row = np.rint(u).astype(int), np.rint(v).astype(int)
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height) & (z > 0)
        found = np.zeros_like(z)
        found[inside] = town.depths[j][row[inside], col[inside]]
        shared = inside & (np.abs(found - z) < 0.01 * z)
        assert shared.mean() > 0.3, f"view {i} and its best neighbour {j}"


def test_gt_points_lie_on_seen_surfaces_one_per_voxel(town):
    cloud = o3d.t.io.read_point_cloud(str(town.root / "gt_points.ply"))
    points = cloud.point.positions.numpy().astype(np.float64)
    colors = cloud.point.colors.numpy()
    assert len(points) == town.meta["gt_points"] > 5000 and colors.shape == points.shape
    assert colors.dtype == np.uint8 and colors.std() > 5
    voxel = town.meta["gt_voxel_m"]
    assert voxel == pytest.approx(0.5 * town.meta["gsd_m"])
    assert len(np.unique(np.floor(points / voxel), axis=0)) == len(points)
    sample = points[np.random.default_rng(0).choice(len(points), 300, replace=False)]
    best = np.full(len(sample), np.inf)
    height, width = town.depths[0].shape
    for cam, depth in zip(town.cams, town.depths):
        in_cam = sample @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
        proj = in_cam @ cam.K.T
        z = in_cam[:, 2]
        col, row = np.rint(proj[:, 0] / z).astype(int), np.rint(proj[:, 1] / z).astype(int)
        inside = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        err = np.full(len(sample), np.inf)
        err[inside] = np.abs(depth[row[inside], col[inside]] - z[inside]) / z[inside]
        best = np.minimum(best, err)
    # Each GT point is a pixel centre of some view, back-projected with its exact depth.
    assert np.all(best < 1e-5)


def test_town_has_buildings_trees_and_roads_in_view():
    scene = make_scene(8, SIZE, 3, TOWN)
    labels = render_views(scene.world, scene.cameras[:4]).labels
    for name in ("ground", "wall", "tree"):
        assert np.any(labels == LABEL[name]), name
    assert np.any((labels == LABEL["flat_roof"]) | (labels == LABEL["pitched_roof"]))
