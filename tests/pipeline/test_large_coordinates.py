"""A scene in UTM-sized coordinates (shifted by 500 km east, 5,000 km north, 300 m up) gives the
same depth, cloud, LAZ and DSM as the scene at the origin, to the millimetre: the readers take
the offset out before any float32 arithmetic, and every product adds it back in float64."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from pipeline.io.geotiff import read_raster
from pipeline.io.las import read_las
from pipeline.io.mvsnet_cam import read_cam_file, write_cam_file
from pipeline.io.ply import PlyCloud, read_ply, write_ply
from pipeline.scene.readers import read_scene
from pipeline.runner import run_pipeline
from run_helpers import run_config, store_arrays

SHIFT = np.array([500_000.0, 5_000_000.0, 300.0])
SETTINGS = ("cluster.scheduler_address=synchronous", "dsm.cell_m=2.5")
# The shifted scene is in UTM zone 32N; the one at the origin in a transverse Mercator whose
# false origin is there (EPSG:32632 is refused for it: (0, 0) is outside the zone).
FAR_CRS = "scene.crs=EPSG:32632"
NEAR_CRS = "scene.crs=+proj=tmerc +lat_0=0 +lon_0=9 +k=0.9996 +x_0=0 +y_0=0 +ellps=WGS84 +units=m"


def shifted_copy(scene, out):
    """The scene at ``scene`` with every world point moved by SHIFT (cams, ground truth)."""
    shutil.copytree(scene, out)
    for path in sorted((out / "cams").glob("*_cam.txt")):
        cam = read_cam_file(path)
        T = cam.cam_from_world.copy()
        T[:3, 3] = T[:3, 3] - T[:3, :3] @ SHIFT       # x_cam = R (p - SHIFT) + t
        write_cam_file(path, T, cam.K, cam.depth_min, cam.depth_max, cam.depth_num)
    gt = read_ply(scene / "gt_points.ply")
    write_ply(out / "gt_points.ply", PlyCloud(gt.points + SHIFT, gt.colors))
    return out


@pytest.fixture(scope="module")
def runs(run_scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("large")
    scene = shifted_copy(run_scene[0], root / "shifted_scene")
    near, far = root / "near", root / "far"
    for src, out, crs in ((run_scene[0], near, NEAR_CRS), (scene, far, FAR_CRS)):
        assert run_pipeline(src, out, run_config(*SETTINGS, crs)).complete
    return near, far, scene


def test_the_reader_takes_the_offset_out(runs):
    scene = read_scene(runs[2])
    assert scene.world_offset.tolist() == [500_000.0, 5_000_000.0, 0.0]
    assert np.abs(np.stack([v.center_world for v in scene.views])).max() < 1_000


def test_depth_is_the_same(runs):
    near, far = store_arrays(runs[0]), store_arrays(runs[1])
    depth_near, depth_far = near["depth"], far["depth"]
    valid = depth_near > 0
    relative = np.abs(depth_far - depth_near)[valid] / depth_near[valid]
    assert (relative < 1e-4).mean() > 0.999
    assert (near["mask"] == far["mask"]).mean() > 0.999


def test_cloud_and_laz_keep_millimetres(runs):
    near, far = read_ply(runs[0] / "merged.ply"), read_ply(runs[1] / "merged.ply")
    assert abs(len(near) - len(far)) <= 0.002 * len(near)
    if len(near) == len(far):
        assert np.abs(far.points - SHIFT - near.points).max() < 1e-3
    las = read_las(runs[1] / "merged.laz")
    # LAS stores 1 mm steps: each coordinate within half a step, and so is each median
    np.testing.assert_allclose(las["points"], far.points, rtol=0, atol=0.0005 + 1e-9)
    np.testing.assert_allclose(np.median(las["points"], axis=0), np.median(far.points, axis=0),
                               rtol=0, atol=0.0005 + 1e-9)
    import pyproj
    assert pyproj.CRS.from_wkt(las["crs_wkt"]).to_epsg() == 32632


def test_the_merge_reads_its_cloud_once_and_writes_the_laz_of_two_passes(runs, tmp_path):
    """The fuse markers hold their tiles' product bounds; from them the merge writes the LAZ
    that reading the merged cloud twice (bounds, then points) gives."""
    import json

    from pipeline.io.las import ply_to_las
    from pipeline.stages.registry import REGISTRY
    from pipeline.store import RunStore
    from tiling.product_frame import ProductFrame

    far = runs[1]
    store = RunStore.open(far, REGISTRY)
    records = [store.done_record("fuse", t) for t in store.done_keys("fuse")]
    assert records and all("product_min" in r for r in records if r["num_points"])
    written = read_las(far / "merged.laz")
    products = ProductFrame.from_dict({**json.loads(written["frame_json"]),
                                       "crs_wkt": written["crs_wkt"]})
    ply_to_las(far / "merged.ply", tmp_path / "two_passes.laz", to_product=products.from_file,
               crs_wkt=products.crs_wkt, frame_json=products.frame_json())
    assert (tmp_path / "two_passes.laz").read_bytes() == (far / "merged.laz").read_bytes()


def test_the_dsm_is_the_same_moved(runs):
    near, near_grid, _, _ = read_raster(runs[0] / "dsm.tif")
    far, far_grid, crs, _ = read_raster(runs[1] / "dsm.tif")
    assert "32632" in crs or "UTM zone 32N" in crs
    assert far_grid.col0 - near_grid.col0 == 500_000 / 2.5
    assert far_grid.row0 - near_grid.row0 == 5_000_000 / 2.5
    assert far.shape == near.shape
    both = np.isfinite(near) & np.isfinite(far)
    assert both.mean() > 0.5 and (np.isfinite(near) == np.isfinite(far)).mean() > 0.99
    assert (np.abs(far[both] - 300.0 - near[both]) < 1e-3).mean() > 0.99


def test_an_exported_scene_keeps_the_file_coordinates(runs, tmp_path):
    from pipeline.writers.mvsnet import write_mvsnet_scene

    scene = read_scene(runs[2])
    write_mvsnet_scene(scene, tmp_path / "export")
    for k, view in enumerate(scene.views):
        written = read_cam_file(tmp_path / "export" / "cams" / f"{k:08d}_cam.txt")
        original = read_cam_file(runs[2] / "cams" / f"{view.name}_cam.txt")
        np.testing.assert_allclose(written.cam_from_world, original.cam_from_world, rtol=0,
                                   atol=1e-6)
