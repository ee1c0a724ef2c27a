"""MVSNet / Tanks and BlendedMVS readers and layout detection, on hand-written fixtures."""

import cv2
import numpy as np
import pytest

from pipeline.image_io import read_depth_gt
from pipeline.io.pfm import write_pfm
from pipeline.scene.readers import detect_layout, read_scene

K = np.array([[300.5, 0.0, 31.75], [0.0, 301.25, 23.5], [0.0, 0.0, 1.0]])
ROT = np.array([[0.6, -0.8, 0.0], [0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])


def _pose(i):
    pose = np.eye(4)
    pose[:3, :3] = ROT if i % 2 else np.eye(3)
    pose[:3, 3] = [0.25 * i, -1.5, 2.0 + i]
    return pose


def _cam_text(pose, depth_line):
    rows = ["extrinsic"] + [" ".join(repr(float(v)) for v in r) for r in pose] + ["", "intrinsic"]
    rows += [" ".join(repr(float(v)) for v in r) for r in K] + ["", depth_line, ""]
    return "\n".join(rows)


def _write_views(root, image_dir, cam_dir, ids, depth_lines, size=(64, 48)):
    (root / image_dir).mkdir(parents=True)
    (root / cam_dir).mkdir(parents=True, exist_ok=True)
    for i, depth_line in zip(ids, depth_lines):
        cv2.imwrite(str(root / image_dir / f"{i:08d}.jpg"), np.full((size[1], size[0], 3), 90,
                                                                   np.uint8))
        (root / cam_dir / f"{i:08d}_cam.txt").write_text(_cam_text(_pose(i), depth_line))


PAIR = "3\n0\n2 2 10.5 5 3.25\n2\n1 0 10.5\n5\n0\n"


def _mvsnet_scene(root):
    _write_views(root, "images", "cams", [0, 2, 5], ["425 2.5", "1.5 0.25 96 30.0", "2 0.5 64"])
    (root / "pair.txt").write_text(PAIR)
    return root


def test_mvsnet_layout_cameras_ranges_and_pairs(tmp_path):
    root = _mvsnet_scene(tmp_path / "scene")
    assert detect_layout(root) == "mvsnet"
    scene = read_scene(root)
    assert scene.layout == "mvsnet"
    assert [v.name for v in scene.views] == ["00000000", "00000002", "00000005"]
    for k, i in enumerate([0, 2, 5]):
        view = scene.views[k]
        np.testing.assert_array_equal(view.K, K)
        np.testing.assert_array_equal(view.cam_from_world, _pose(i))
        assert (view.width, view.height) == (64, 48) and view.transform is None
    # DTU style (2 numbers: 192 planes), BlendedMVS style (4 numbers), 3 numbers.
    assert (scene.views[0].depth_min, scene.views[0].depth_max) == (425.0, 425.0 + 2.5 * 191)
    assert (scene.views[1].depth_min, scene.views[1].depth_max) == (1.5, 30.0)
    assert (scene.views[2].depth_min, scene.views[2].depth_max) == (2.0, 2.0 + 0.5 * 63)
    # pair ids are image stems; neighbours are indices into scene.views
    assert scene.views[0].neighbors == ((1, 10.5), (2, 3.25))
    assert scene.views[1].neighbors == ((0, 10.5),)
    assert scene.views[2].neighbors == ()


def test_blendedmvs_layout_with_ground_truth(tmp_path):
    root = tmp_path / "bmvs"
    _write_views(root, "blended_images", "cams", [0, 1], ["1.5 0.25 128 33.25"] * 2)
    cv2.imwrite(str(root / "blended_images" / "00000000_masked.jpg"),
                np.zeros((48, 64, 3), np.uint8))
    (root / "cams" / "pair.txt").write_text("2\n0\n1 1 7.0\n1\n1 0 7.0\n")
    (root / "rendered_depth_maps").mkdir()
    depth = np.linspace(2, 9, 64 * 48, dtype=np.float32).reshape(48, 64)
    write_pfm(root / "rendered_depth_maps" / "00000001.pfm", depth)
    assert detect_layout(root) == "blendedmvs"
    scene = read_scene(root)
    assert scene.layout == "blendedmvs" and len(scene) == 2  # the masked image is not a view
    assert scene.views[0].depth_gt_path is None
    assert scene.views[1].depth_gt_path == root / "rendered_depth_maps" / "00000001.pfm"
    np.testing.assert_array_equal(read_depth_gt(scene.views[1]), depth)
    assert scene.views[1].depth_max == 33.25 and scene.views[1].neighbors == ((0, 7.0),)


def test_max_size_resizes_at_read(tmp_path):
    scene = read_scene(_mvsnet_scene(tmp_path / "scene"), max_size=32)
    view = scene.views[0]
    assert (view.width, view.height) == (32, 24)
    np.testing.assert_allclose(view.K[0], [300.5 / 2, 0, (31.75 + 0.5) / 2 - 0.5])


def test_pair_entry_with_missing_view_names_file_and_id(tmp_path):
    root = _mvsnet_scene(tmp_path / "scene")
    (root / "pair.txt").write_text("1\n0\n1 7 1.0\n")
    with pytest.raises(ValueError, match=r"pair\.txt: view id 7"):
        read_scene(root)


def test_malformed_cam_file_names_file_and_field(tmp_path):
    root = _mvsnet_scene(tmp_path / "scene")
    cam = root / "cams" / "00000002_cam.txt"
    cam.write_text(cam.read_text().replace("301.25", "abc"))
    with pytest.raises(ValueError, match=r"00000002_cam\.txt: field 'intrinsic'"):
        read_scene(root)


def test_image_without_cam_file_is_an_error(tmp_path):
    root = _mvsnet_scene(tmp_path / "scene")
    (root / "cams" / "00000005_cam.txt").unlink()
    with pytest.raises(ValueError, match=r"no cam file for image\(s\) 00000005\.jpg"):
        read_scene(root)


def test_non_integer_image_stem_is_an_error(tmp_path):
    root = _mvsnet_scene(tmp_path / "scene")
    cv2.imwrite(str(root / "images" / "extra.jpg"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"extra\.jpg: mvsnet images are named by integer id"):
        read_scene(root)


def test_unknown_layout_lists_what_was_looked_for(tmp_path):
    (tmp_path / "images").mkdir()
    with pytest.raises(ValueError, match=r"no known scene layout.*blendedmvs.*mvsnet.*colmap"):
        read_scene(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_scene(tmp_path / "absent")
