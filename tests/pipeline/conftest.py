"""Fixtures of the ``d2hc run`` tests: one small synthetic survey per session and one
undisturbed reference run of it on a LocalCluster of 2 worker processes."""

from __future__ import annotations

import json

import pytest

from pipeline.synth import synthesize_scene
from run_helpers import run_config


@pytest.fixture(scope="session")
def run_scene(tmp_path_factory):
    """(scene folder, its synth metadata): 8 views of 128x96 px with ground-truth points."""
    root = synthesize_scene(tmp_path_factory.mktemp("run_scene"), 8, size=(128, 96), seed=1)
    return root, json.loads((root / "synth_meta.json").read_text())


@pytest.fixture(scope="session")
def reference_run(run_scene, tmp_path_factory):
    """(run folder, RunSummary) of an undisturbed run of ``run_scene`` on 2 worker processes."""
    from pipeline.runner import run_pipeline

    out = tmp_path_factory.mktemp("reference") / "out"
    summary = run_pipeline(run_scene[0], out, run_config())
    assert summary.complete, summary
    return out, summary
