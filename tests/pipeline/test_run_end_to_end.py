"""``d2hc run`` end to end on a LocalCluster of 2 worker processes: the merged cloud against
the synthetic scene's ground truth, the run folder's contents, ``d2hc status``, and the
network path with an (untrained) checkpoint."""

from __future__ import annotations

import numpy as np
import yaml

from configs.loader import to_dict
from fusion.metrics import cloud_metrics
from pipeline.cli import main
from pipeline.io.ply import read_ply
from pipeline.store import RunStore
from pipeline.stages.registry import REGISTRY
from run_helpers import run_args, run_config


def test_merged_cloud_matches_ground_truth(reference_run, run_scene):
    out, summary = reference_run
    root, meta = run_scene
    cloud = read_ply(out / "merged.ply")
    assert summary.complete and summary.num_points == len(cloud) > 5000
    assert cloud.colors is not None
    assert set(cloud.attributes) == {"c_geo", "num_consistent", "view"}
    gt = read_ply(root / "gt_points.ply").points
    metrics = cloud_metrics(cloud.points, gt, taus=[2 * meta["gsd_m"]])["per_tau"][0]
    # the plane sweep through the calibrated filter: P 0.885, R 0.721 (the paper's: 0.966, 0.378)
    assert metrics["precision"] >= 0.85
    assert metrics["f_score"] >= 0.7
    # every stage done, each key once; the config written next to the outputs loads back
    by_stage = {s.stage: s for s in summary.stages}
    tiles = summary.num_tiles
    assert [(s.done, s.total, s.failed) for s in summary.stages] == \
        [(8, 8, 0), (8, 8, 0), (1, 1, 0), (tiles, tiles, 0), (1, 1, 0), (tiles + 1, tiles + 1, 0),
         (tiles + 2, tiles + 2, 0), (1, 1, 0)]
    assert by_stage["infer"].computed == 8 and by_stage["filter"].computed == 8
    resolved = to_dict(run_config("scene.max_size_px=null"))   # auto, on 128x96 files
    assert yaml.safe_load((out / "config.yaml").read_text()) == resolved
    assert RunStore.open(out, REGISTRY).config == resolved


def test_every_point_names_the_view_it_was_seen_from(reference_run, run_scene):
    """Provenance: a point's ``view`` is a view in whose image it lies, in front of the camera."""
    from pipeline.scene.readers import read_scene

    cloud = read_ply(reference_run[0] / "merged.ply")
    scene = read_scene(run_scene[0])
    views = cloud.attributes["view"]
    assert set(np.unique(views)) == set(range(len(scene)))
    for v, view in enumerate(scene.views):
        pts = cloud.points[views == v]
        cam = pts @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
        uv = cam @ view.K.T
        x, y = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        assert (cam[:, 2] > 0).all()
        assert ((x > -0.5) & (x < view.width - 0.5) & (y > -0.5) & (y < view.height - 0.5)).all()


def test_depth_stored_per_view_and_model_built_once_per_worker(reference_run, run_scene):
    out, summary = reference_run
    store = RunStore.open(out, REGISTRY)
    assert store.shape == (8, 96, 128)
    infer = [r for r in summary.reports if r.stage == "infer"]
    assert sorted(v for r in infer for v in r.computed) == list(range(8))
    workers = {r.worker for r in infer}
    assert len(workers) == 2  # both worker processes inferred
    for worker in workers:     # one estimator per process, whatever the number of its tasks
        assert {r.model_loads for r in infer if r.worker == worker} == {1}
    # filter bounds recorded per view, and the points they count are the merged cloud's
    counts = sum(int(store.read("num_points", v)) for v in range(8))
    assert counts == summary.num_points
    for v in range(8):
        mask = store.read("mask", v)
        assert int(store.read("num_points", v)) == int(mask.sum())
        assert np.isfinite(store.read("ground_bounds", v)).all()


def test_status_reports_a_complete_run(reference_run, capsys):
    out, _ = reference_run
    assert main(["status", str(out)]) == 0
    text = capsys.readouterr().out
    assert "complete" in text
    for stage, count in (("infer", "8/8"), ("filter", "8/8"), ("merge", "1/1")):
        assert any(line.split()[:2] == [stage, count] for line in text.splitlines())


def test_network_estimator_end_to_end(run_scene, tmp_path, capsys):
    import torch

    from model.config import ModelConfig
    from model.network import DHRMVSNet
    from pipeline.checkpoints import save_checkpoint

    torch.manual_seed(0)
    checkpoint = tmp_path / "untrained.pt"
    save_checkpoint(checkpoint, DHRMVSNet(ModelConfig()))
    out = tmp_path / "out"
    status = main(["run", str(run_scene[0]), str(out), *run_args(
        "model.estimator=network", f"model.checkpoint={checkpoint}", "model.depth.num_depths=8",
        "model.compile=false")])   # the compiled step: tests/model/test_fast_path.py
    text = capsys.readouterr().out
    assert status == 0, text
    store = RunStore.open(out, REGISTRY)
    for v in range(8):  # garbage depth, but inside each view's hypotheses' range
        depth = store.read("depth", v)
        prob = store.read("prob", v)
        assert np.isfinite(depth).all() and (depth > 0).all()
        assert ((prob >= 0) & (prob <= 1)).all()
    cloud = read_ply(out / "merged.ply")   # few or no points pass the filter: still a valid PLY
    assert f"{len(cloud):,} points" in text
