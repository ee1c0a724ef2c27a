"""Filtering on a ``pipeline.synth`` scene (buildings, trees, terrain): outliers removed and the
fused cloud precise against the scene's independently sampled ``gt_points.ply``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fusion.backproject import concat_view_points, view_points
from fusion.consistency import FilterConfig, filter_depth
from fusion.metrics import cloud_metrics
from pipeline.image_io import read_depth_gt
from pipeline.io.ply import read_ply
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene


@pytest.fixture(scope="module")
def synth_scene(tmp_path_factory):
    root = synthesize_scene(tmp_path_factory.mktemp("synth"), 6, size=(96, 72), seed=3)
    scene = read_scene(root, multiple=1)
    meta = json.loads((root / "synth_meta.json").read_text())
    return scene, [read_depth_gt(v) for v in scene.views], read_ply(root / "gt_points.ply"), meta


@pytest.mark.parametrize("scaling", ["none", "in_frame"])
def test_synth_outliers_removed_and_cloud_precise(synth_scene, scaling):
    scene, gt_depths, gt_cloud, meta = synth_scene
    rng = np.random.default_rng(0)
    depths, outliers = [], []
    for gt in gt_depths:
        valid = gt > 0
        is_outlier = valid & (rng.random(gt.shape) < 0.10)
        noisy = gt.copy()
        noisy[is_outlier] = rng.uniform(gt[valid].min(), gt[valid].max(), int(is_outlier.sum()))
        depths.append(torch.from_numpy(noisy))
        outliers.append(is_outlier)
    parts, kept_outliers = [], []
    for i, view in enumerate(scene.views):
        src = scene.neighbor_indices(i)
        result = filter_depth(depths[i], None, view.K, view.cam_from_world,
                              torch.stack([depths[j] for j in src]),
                              np.stack([scene.views[j].K for j in src]),
                              np.stack([scene.views[j].cam_from_world for j in src]),
                              FilterConfig(dynamic_tau_scaling=scaling))
        kept_outliers.append(result.mask.numpy()[outliers[i]])
        parts.append(view_points(result, view.K, view.cam_from_world, view_index=i))
    assert np.concatenate(kept_outliers).mean() <= 0.05
    cloud = concat_view_points(parts)
    assert len(cloud) > 0.3 * sum(int((d > 0).sum()) for d in gt_depths)
    metrics = cloud_metrics(cloud.points.numpy(), gt_cloud.points, taus=[meta["gsd_m"]])
    assert metrics["per_tau"][0]["precision"] >= 0.99
