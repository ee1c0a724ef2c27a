"""``d2hc info``: the summary a user reads before running the pipeline."""

import argparse

import cv2
import numpy as np

from pipeline.commands import info
from pipeline.commands.info import describe_scene
from pipeline.scene import ImageTransform, Scene, View


def _view(name, neighbors, depth=(2.0, 10.0), transform=None):
    return View(name=name, image_path=f"/data/{name}.jpg", width=64, height=48, K=np.eye(3),
                cam_from_world=np.eye(4), depth_min=depth[0], depth_max=depth[1],
                neighbors=neighbors, transform=transform)


def test_summary_counts_sizes_ranges_and_neighbours():
    t = ImageTransform((130, 97), (64, 48), (0, 0), (64, 48))
    views = [_view("a", ((1, 2.0), (2, 1.0)), (1.0, 9.0), t),
             _view("b", ((0, 2.0),), (2.0, 10.0), t),
             _view("c", (), (4.0, 30.0))]
    text = describe_scene(Scene(root="/data", layout="mvsnet", views=tuple(views)))
    assert "layout:  mvsnet" in text and "views:   3" in text
    assert "64x48 (resized/cropped from 130x97): 2 view(s)" in text
    assert "64x48: 1 view(s)" in text
    assert "depth min: min 1 / median 2 / max 4" in text
    assert "depth max: min 9 / median 10 / max 30" in text
    assert "neighbours per view: min 0 / median 1 / max 2" in text
    assert "WARNING: view c (/data/c.jpg) has no neighbours" in text
    assert "view a" not in text and "view b" not in text


def test_many_views_without_neighbours_are_summarised():
    views = tuple(_view(f"v{k:03d}", ()) for k in range(25))
    text = describe_scene(Scene(root="/data", layout="colmap", views=views))
    warnings = [line for line in text.splitlines() if line.startswith("WARNING")]
    assert len(warnings) == info.MAX_LISTED_WARNINGS + 1
    assert warnings[-1] == "WARNING: ... and 15 more views without neighbours (25 in all)"


def test_info_command_reads_a_scene_folder(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    (tmp_path / "cams").mkdir()
    for i in range(2):
        cv2.imwrite(str(tmp_path / "images" / f"{i:08d}.jpg"), np.zeros((48, 64, 3), np.uint8))
        (tmp_path / "cams" / f"{i:08d}_cam.txt").write_text(
            "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n50 0 32\n0 50 24\n"
            f"0 0 1\n\n{1 + i} 0.5 64 {20 + i}\n")
    (tmp_path / "pair.txt").write_text("2\n0\n1 1 3.0\n1\n0\n")
    parser = argparse.ArgumentParser()
    info.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["info", str(tmp_path), "--max-size", "32"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "views:   2" in out and "32x24 (resized/cropped from 64x48): 2 view(s)" in out
    assert "depth max: min 20 / median 20.5 / max 21" in out
    assert "WARNING: view 00000001" in out and "WARNING: view 00000000" not in out
