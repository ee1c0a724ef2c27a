"""A run fed with perfect depth: the ceiling that filtering, fusion and the rasters reach on a
scene with ground-truth depth maps (``d2hc synth`` scenes, BlendedMVS' rendered depth)."""

from __future__ import annotations

import os

import numpy as np

from configs.loader import to_dict
from pipeline.config import RunConfig
from pipeline.image_io import read_depth_gt
from pipeline.runner.driver import (checkpoint_fingerprint, fingerprints, resolved_config,
                                    scene_size)
from pipeline.scene import Scene
from pipeline.stages.registry import REGISTRY
from pipeline.store import RunStore


def seed_true_depth(scene: Scene, out: str | os.PathLike, config: RunConfig) -> None:
    """Create the run store in ``out`` for ``scene`` and ``config`` with the infer stage done from
    each view's ground-truth depth (probability 1 where there is a surface, 0 elsewhere):
    ``run_pipeline`` on ``out`` with the same config then filters and fuses perfect depth.
    ValueError naming the view when one has no ground-truth depth map."""
    height, width = scene_size(scene)
    missing = [v.name for v in scene.views if v.depth_gt_path is None]
    if missing:
        raise ValueError(f"scene {scene.root}: view {missing[0]} has no ground-truth depth map "
                         f"({len(missing)} views lack one)")
    config = resolved_config(config, scene)     # as run_pipeline will fingerprint it
    store = RunStore.create_or_open(out, REGISTRY, len(scene), height, width,
                                    fingerprints(scene, config, checkpoint_fingerprint(config)),
                                    to_dict(config))
    for i, view in enumerate(scene.views):
        depth = read_depth_gt(view)
        store.write_view("infer", i, depth=depth, prob=(depth > 0).astype(np.float32))
