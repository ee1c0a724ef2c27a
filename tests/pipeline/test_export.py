"""MVSNet-layout export: exact round trips, resized export, ``d2hc convert``."""

import argparse

import cv2
import numpy as np
import pytest

from pipeline.commands import convert
from pipeline.image_io import read_image
from pipeline.scene.readers import read_scene
from pipeline.scene import Scene, View
from pipeline.scene.sizing import fit_scene
from pipeline.writers.mvsnet import write_mvsnet_scene

NAMES = ["DSC_0102", "DSC_0007", "aerial_b"]  # not integers, not in id order


def _known_scene(tmp_path, size=(40, 30)):
    rng = np.random.default_rng(0)
    views = []
    for k, name in enumerate(NAMES):
        path = tmp_path / "src" / f"{name}.png"
        path.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(path), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
        pose = np.eye(4)
        pose[:3, :3] = [[0.6, 0.0, -0.8], [0.0, 1.0, 0.0], [0.8, 0.0, 0.6]] if k == 1 else np.eye(3)
        pose[:3, 3] = [1.25 * k, -0.5, 3.0]
        K = np.array([[55.5 + k, 0.0, 19.25], [0.0, 56.0, 14.75], [0.0, 0.0, 1.0]])
        neighbors = tuple((j, 1.5 * (j + 1)) for j in range(len(NAMES)) if j != k)
        views.append(View(name=name, image_path=path, width=size[0], height=size[1], K=K,
                          cam_from_world=pose, depth_min=0.5 + k, depth_max=12.75 + k,
                          neighbors=neighbors))
    return Scene(root=tmp_path / "src", layout="test", views=tuple(views))


def _by_name(scene):
    return {v.name: v for v in scene.views}


def test_round_trip_is_exact(tmp_path):
    scene = _known_scene(tmp_path)
    write_mvsnet_scene(scene, tmp_path / "out")
    back = read_scene(tmp_path / "out", multiple=1)  # 40x30: no crop to multiples of 4
    assert back.layout == "mvsnet"
    assert [v.name for v in back.views] == sorted(NAMES)  # names survive, views sorted by name
    got = _by_name(back)
    for view in scene.views:
        b = got[view.name]
        np.testing.assert_array_equal(b.K, view.K)
        np.testing.assert_array_equal(b.cam_from_world, view.cam_from_world)
        assert (b.depth_min, b.depth_max) == (view.depth_min, view.depth_max)
        assert (b.width, b.height, b.transform) == (view.width, view.height, None)
        assert b.image_path.read_bytes() == view.image_path.read_bytes()
        assert [(back.views[j].name, s) for j, s in b.neighbors] == \
            [(scene.views[j].name, s) for j, s in view.neighbors]


def test_resized_export_writes_what_the_network_sees(tmp_path):
    scene = fit_scene(_known_scene(tmp_path), max_size=20, multiple=4)
    assert scene.views[0].transform is not None
    write_mvsnet_scene(scene, tmp_path / "out")
    back = _by_name(read_scene(tmp_path / "out"))
    for view in scene.views:
        b = back[view.name]
        assert (b.width, b.height, b.transform) == (20, 12, None)
        np.testing.assert_allclose(b.K, view.K, rtol=1e-10)
        np.testing.assert_array_equal(read_image(b), read_image(view))  # PNG: lossless


def test_export_refuses_views_without_depth_range_and_full_folders(tmp_path):
    scene = _known_scene(tmp_path)
    no_range = scene.with_views([scene.views[0].with_(depth_min=None)] + list(scene.views[1:]))
    with pytest.raises(ValueError, match="DSC_0102.*no depth range"):
        write_mvsnet_scene(no_range, tmp_path / "out")
    write_mvsnet_scene(scene, tmp_path / "out")
    with pytest.raises(ValueError, match="already holds files"):
        write_mvsnet_scene(scene, tmp_path / "out")


def _run(argv):
    parser = argparse.ArgumentParser()
    convert.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_convert_command_exports_resized_scene(tmp_path, capsys):
    write_mvsnet_scene(_known_scene(tmp_path), tmp_path / "mvs")
    argv = ["convert", str(tmp_path / "mvs"), str(tmp_path / "small"), "--max-size", "20"]
    assert _run(argv) == 0
    assert "wrote 3 views" in capsys.readouterr().out
    small = read_scene(tmp_path / "small")
    assert [v.name for v in small.views] == sorted(NAMES)
    assert all((v.width, v.height) == (20, 12) for v in small.views)
    expected = read_scene(tmp_path / "mvs", max_size=20)
    for a, b in zip(small.views, expected.views):
        np.testing.assert_allclose(a.K, b.K, rtol=1e-10)
        assert a.neighbors == b.neighbors
