"""``d2hc eval --tiepoints OUT``: a run's depth maps against its COLMAP scene's tie points.

Exact cases on run folders prepared as ``d2hc run`` prepares them (``prepare_run``: the scene
read, resized and cropped, recentred, undistorted into ``OUT/work``) with hand-made maps in the
store, whose depth is true at each tie point's pixel except known ones; expected pixels come
from COLMAP's own projection of the points. Then a real run, its JSON, table and report."""

from __future__ import annotations

import json
import re

import numpy as np
import pycolmap
import pytest

from pipeline.cli import main
from pipeline.config import load_run_config
from pipeline.runner.driver import prepare_run
from pipeline.tiepoint_eval import evaluate_tiepoints, model_to_scene_shift
from test_readers_colmap import OPENCV, POINTS, _build_model, _pose

PINHOLE = {1: ("PINHOLE", 120, 96, [100.0, 104.0, 60.5, 48.25])}
# one torch thread: the suite runs in two processes on two cores, and two threads each then
# stall at every parallel region (a full-disk test took 38 s instead of 3.5 s)
FAST = ["--scheduler", "synchronous", "--no-progress", "--set", "model.estimator=planesweep",
        "--set", "model.depth.num_depths=8", "--set", "model.torch_threads=1"]
SHIFT = np.array([500_000.0, 5_000_000.0, 300.0])
SEEN = np.ones((len(POINTS), 4), bool)
SEEN[4, 3] = False                       # point 4: a track of 3 images, not seen by view 3
SEEN[5, 2:] = False                      # point 5: a track of 2 images, no tie point


def _scene(root, cameras=PINHOLE, seen=None, shift=None):
    """A 4-image COLMAP scene (moved by ``shift`` when given); (root, COLMAP keypoints)."""
    keypoints = _build_model(root / "sparse", root / "images", cameras, [1, 1, 1, 1], seen=seen)
    if shift is not None:
        rec = pycolmap.Reconstruction(str(root / "sparse"))
        rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(), shift))
        rec.write_binary(str(root / "sparse"))
    return root, keypoints


def _prepared(scene, out, *overrides):
    """A run folder as ``d2hc run`` prepares it, with run.json naming the scene."""
    config = load_run_config(None, ["model.estimator=planesweep", *overrides])
    run = prepare_run(scene, out, config)
    (out / "run.json").write_text(json.dumps({"state": "complete", "scene": run.ctx.scene_path}))
    return run


def _write_maps(store, v, depth, mask):
    """The view's infer and filter arrays: ``depth`` everywhere, kept where ``mask``."""
    shape = depth.shape
    store.write_view("infer", v, depth=depth, prob=np.ones(shape, np.float32))
    store.write_view("filter", v, filtered_depth=np.where(mask, depth, 0).astype(np.float32),
                     mask=mask, c_geo=np.ones(shape, np.float32),
                     num_consistent=mask.astype(np.uint8), ground_bounds=np.zeros(4),
                     num_points=np.int64(mask.sum()))


def _true_depth(i):
    R, t = _pose(i)
    return (POINTS @ R.T + t)[:, 2]


def test_shares_are_exact_through_resize_crop_and_recentring(tmp_path):
    """90 px max side: 120x96 resized by 0.75 to 90x72, cropped to 88x72 at x = 1; the model
    500 km off the origin. Point 0 is 2 % off in every view, point 1 0.3 % off in view 2; point
    5 (a track of 2 images) has a wrong depth everywhere but is no tie point; the filter drops
    point 3 in view 1."""
    scene, keypoints = _scene(tmp_path / "scene", seen=SEEN, shift=SHIFT)
    out = tmp_path / "out"
    run = _prepared(scene, out, "scene.max_size_px=90")
    assert run.scene.world_offset.any() and run.store.shape == (4, 72, 88)
    for i in range(4):
        cols = np.rint(keypoints[i][:, 0] * 0.75 - 0.5 - 1).astype(int)   # file px: kp - 0.5
        rows = np.rint(keypoints[i][:, 1] * 0.75 - 0.5).astype(int)
        assert ((cols >= 0) & (cols < 88) & (rows >= 0) & (rows < 72)).all()
        assert len(set(zip(cols, rows))) == len(POINTS)
        factor = np.ones(len(POINTS))
        factor[[0, 5]] = [1.02, 1.5]
        if i == 2:
            factor[1] = 0.997
        depth = np.zeros((72, 88), np.float32)
        depth[rows[SEEN[:, i]], cols[SEEN[:, i]]] = (_true_depth(i) * factor)[SEEN[:, i]]
        mask = depth > 0
        if i == 1:
            mask[rows[3], cols[3]] = False
        _write_maps(run.store, i, depth, mask)

    result = evaluate_tiepoints(out)
    assert (result["num_tie_points"], result["num_observations"], result["num_views"]) == (5, 19, 4)
    assert result["model"] == str(scene.resolve() / "sparse") and result["skipped_views"] == []
    views = {e["name"]: e for e in result["per_view"]}
    assert [views[f"img{i}"]["num_observed"] for i in range(4)] == [5, 5, 5, 4]
    for i, (n, within_01, within_05) in enumerate([(5, 4, 4), (5, 4, 4), (5, 3, 4), (4, 3, 3)]):
        depth = views[f"img{i}"]["depth"]
        assert (depth["num_points"], depth["num_with_depth"]) == (n, n)
        assert depth["within_0.1pct"] == within_01 / n and depth["within_0.5pct"] == within_05 / n
        assert depth["over_1pct"] == 1 / n
    kept = views["img1"]["filtered_depth"]
    assert (kept["num_with_depth"], kept["share_with_depth"], kept["within_0.1pct"]) == (
        4, 0.8, 0.75)
    overall = result["overall"]
    assert overall["depth"]["num_points"] == 19
    assert (overall["depth"]["within_0.1pct"], overall["depth"]["within_0.25pct"],
            overall["depth"]["within_0.5pct"], overall["depth"]["over_1pct"]) == (
        14 / 19, 14 / 19, 15 / 19, 4 / 19)
    assert overall["depth"]["median_rel_error"] < 1e-6
    assert (overall["filtered_depth"]["num_with_depth"], overall["filtered_depth"]["over_1pct"],
            overall["filtered_depth"]["within_0.1pct"]) == (18, 4 / 18, 13 / 18)
    plane = overall["plane"]
    assert plane["num_with_depth"] == 19 and 0 <= plane["within_1pct"] <= 1
    # the model's keypoints are exact projections: tie points without error of their own, so
    # an exact map would score 1 and every pair is precise
    noise = result["tie_point_noise"]
    assert noise["sigma_px"] < 1e-6 and noise["median_rel_depth_sigma"] < 1e-6
    assert set(noise["exact_maps"].values()) == {1.0}
    assert noise["precise"] == overall


def test_a_distorted_model_is_scored_in_the_undistorted_model_the_run_read(tmp_path):
    scene, _ = _scene(tmp_path / "scene", cameras=OPENCV)
    out = tmp_path / "out"
    run = _prepared(scene, out, "scene.size_multiple=1")
    model = out.resolve() / "work" / "undistorted" / "sparse"
    rec = pycolmap.Reconstruction(str(model))
    _, height, width = run.store.shape
    for img in rec.images.values():
        uv = rec.cameras[img.camera_id].img_from_cam(
            POINTS @ img.cam_from_world().rotation.matrix().T + img.cam_from_world().translation)
        cols, rows = np.rint(uv - 0.5).astype(int).T
        depth = np.zeros((height, width), np.float32)
        depth[rows, cols] = _true_depth(img.image_id - 1)
        _write_maps(run.store, img.image_id - 1, depth, depth > 0)
    result = evaluate_tiepoints(out)
    assert result["model"] == str(model)
    assert result["overall"]["depth"]["num_points"] == 4 * len(POINTS)
    assert result["overall"]["depth"]["within_0.1pct"] == 1.0


def test_missing_maps_skip_the_view(tmp_path):
    scene, _ = _scene(tmp_path / "scene")
    run = _prepared(scene, tmp_path / "out")
    _, height, width = run.store.shape
    _write_maps(run.store, 0, np.ones((height, width), np.float32), np.ones((height, width), bool))
    run.store.write_view("infer", 1, depth=np.ones((height, width), np.float32),
                         prob=np.ones((height, width), np.float32))
    result = evaluate_tiepoints(tmp_path / "out")
    assert [e["name"] for e in result["per_view"]] == ["img0"]
    assert [(s["name"], s["reason"]) for s in result["skipped_views"]] == [
        ("img1", "filter not done"), ("img2", "infer not done"), ("img3", "infer not done")]


def test_no_run_no_sparse_model_or_a_changed_scene_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"run\.json: not found; expected the run folder"):
        evaluate_tiepoints(tmp_path)
    assert main(["eval", "--tiepoints", str(tmp_path)]) == 2
    assert "d2hc eval: error:" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "gt.ply"), "--tiepoints", str(tmp_path)]) == 2
    assert "one cloud" in capsys.readouterr().err
    (tmp_path / "run.json").write_text(json.dumps({"scene": str(tmp_path)}))
    with pytest.raises(ValueError, match=r"store\.zarr: no run store"):
        evaluate_tiepoints(tmp_path)

    from pipeline.synth import synthesize_scene
    synth = synthesize_scene(tmp_path / "synth", 3, size=(64, 48), seed=2)
    _prepared(synth, tmp_path / "synth_out")
    with pytest.raises(ValueError, match=r"synth: a \w+ scene has no SfM tie points; "
                                         r"--tiepoints expects a COLMAP scene"):
        evaluate_tiepoints(tmp_path / "synth_out")

    scene, _ = _scene(tmp_path / "scene")
    _prepared(scene, tmp_path / "out")
    rec = pycolmap.Reconstruction(str(scene / "sparse"))
    rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(), [0.5, 0.0, 0.0]))
    rec.write_binary(str(scene / "sparse"))
    with pytest.raises(ValueError, match="differs from the scene the run"):
        evaluate_tiepoints(tmp_path / "out")


def test_a_real_run_evaluated_written_and_reported(tmp_path, capsys):
    scene, _ = _scene(tmp_path / "scene")
    out = tmp_path / "out"
    assert main(["run", str(scene), str(out), *FAST]) == 0
    capsys.readouterr()
    assert main(["eval", "--tiepoints", str(out), "--write", str(out / "eval.json")]) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)["tiepoints"]
    assert json.loads((out / "eval.json").read_text()) == {"tiepoints": printed}
    assert (printed["num_tie_points"], printed["num_observations"]) == (6, 24)
    assert printed["num_views"] == 4 and len(printed["per_view"]) == 4
    for name in ("depth", "filtered_depth", "plane"):
        s = printed["overall"][name]
        assert s["num_points"] == 24
        assert all(0 <= s[k] <= 1 for k in ("share_with_depth", "within_0.1pct", "within_1pct",
                                            "over_1pct"))
        assert s["within_1pct"] + s["over_1pct"] == pytest.approx(1.0)
        assert s["median_rel_error"] >= 0
    assert printed["overall"]["depth"]["share_with_depth"] == 1.0
    assert printed["cloud"] is None          # 6 tie points: too few for local planes
    assert "plane (oracle)" in captured.err and "kept by filter %" in captured.err

    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    quality = re.search(r'<section id="quality">(.*?)</section>', page, re.S).group(1)
    assert "Depth maps against SfM tie points" in quality and "could not be built" not in quality
    assert "plane fitted to the tie points (oracle)" in quality and "<td>img3</td>" in quality
    within = 100 * printed["overall"]["depth"]["within_1pct"]
    assert f">{within:.1f}%</td>" in quality


def test_model_to_scene_shift_is_the_recentring_and_refuses_other_transforms(tmp_path):
    model = np.stack([np.eye(4)] * 3)
    for i in range(3):
        model[i, :3, :3], model[i, :3, 3] = _pose(i)
    scene = model.copy()
    scene[:, :3, 3] += np.einsum("nij,j->ni", model[:, :3, :3], SHIFT)   # Scene.recentred
    np.testing.assert_allclose(model_to_scene_shift(model, scene, tmp_path), SHIFT, atol=1e-6)
    np.testing.assert_array_equal(model_to_scene_shift(model, model, tmp_path), 0.0)
    scene[1, :3, 3] += 0.1
    with pytest.raises(ValueError, match="more than one translation"):
        model_to_scene_shift(model, scene, tmp_path)


def test_the_merged_cloud_is_scored_at_the_tie_points_in_scene_coordinates(tmp_path):
    from types import SimpleNamespace

    from pipeline.io.ply import PlyCloud, write_ply
    from pipeline.tiepoint_eval import cloud_at_tiepoints

    grid = np.stack(np.meshgrid(np.arange(6.0), np.arange(5.0)), -1).reshape(-1, 2)
    ties = np.column_stack([grid, 0.2 * grid[:, 0]])                 # the plane z = 0.2 x
    normal = np.array([-0.2, 0.0, 1.0]) / np.hypot(0.2, 1.0)
    side = np.array([0.0, 0.1, 0.0])                                 # 0.1 along the plane
    cloud = np.concatenate([ties + side, ties - side, ties + side + 0.05 * normal,
                            ties - side + 0.6 * normal])             # a quarter 0.6 off it
    write_ply(tmp_path / "merged.ply", PlyCloud(points=cloud + SHIFT))  # file coordinates
    scene = SimpleNamespace(world_offset=SHIFT)
    found = cloud_at_tiepoints(tmp_path, scene, None, ties, tau_m=0.25)
    assert found["num_near"] == len(cloud) and found["tau_source"] == "given"
    assert found["precision"] == pytest.approx(0.75)
    assert cloud_at_tiepoints(tmp_path / "nothing", scene, None, ties, tau_m=0.25) is None
