"""Which estimator a run uses when the shipped weights are (not) there."""

import pytest

import pipeline.inference as inference
from pipeline.config import ModelSection


def test_network_without_shipped_weights_falls_back_to_plane_sweep(tmp_path, monkeypatch):
    monkeypatch.setattr(inference, "DEFAULT_WEIGHTS", tmp_path / "absent.pt")
    assert inference.resolve_estimator(ModelSection()).estimator == "planesweep"


def test_shipped_weights_select_the_network(tmp_path, monkeypatch):
    weights = tmp_path / "d2hc_aerial.pt"
    weights.write_bytes(b"x")
    monkeypatch.setattr(inference, "DEFAULT_WEIGHTS", weights)
    assert inference.resolve_estimator(ModelSection()).estimator == "network"


def test_an_explicit_missing_checkpoint_is_an_error_not_a_fallback(tmp_path):
    config = inference.resolve_estimator(ModelSection(checkpoint=str(tmp_path / "nope.pt")))
    assert config.estimator == "network"
    with pytest.raises(FileNotFoundError, match="model.checkpoint"):
        inference.checkpoint_path(config)


def test_prob_radius_and_refinements_reach_the_depth_maps(run_scene, tmp_path):
    """Same view, same weights: the mass around the winner is at least the winner's own
    probability, and each refined depth stays between the winner's neighbouring hypotheses."""
    import dataclasses

    import numpy as np
    import torch

    from model.config import ModelConfig
    from model.network import DHRMVSNet
    from pipeline.checkpoints import save_checkpoint
    from pipeline.scene.readers import read_scene
    from model.hypotheses import DepthSampling

    torch.manual_seed(0)
    weights = tmp_path / "net.pt"
    save_checkpoint(weights, DHRMVSNet(ModelConfig()))
    scene = read_scene(run_scene[0])
    base = ModelSection(checkpoint=str(weights), depth=DepthSampling(16, "inverse_depth"),
                        num_source_views=2, device="cpu", torch_threads=1, prob_radius=0,
                        refinement="none", compile=False)   # eager: one graph, no compiles
    depth0, prob0 = inference.DepthInferencer(base).infer(scene, 3)
    wide = dataclasses.replace(base, prob_radius=1)
    depth1, prob1 = inference.DepthInferencer(wide).infer(scene, 3)
    refined = dataclasses.replace(wide, refinement="local_mean")
    depth2, prob2 = inference.DepthInferencer(refined).infer(scene, 3)
    vertex = dataclasses.replace(wide, refinement="parabola")
    depth3, prob3 = inference.DepthInferencer(vertex).infer(scene, 3)
    assert np.array_equal(depth0, depth1)
    assert (prob1 >= prob0 - 1e-6).all() and (prob1 > prob0 + 1e-3).mean() > 0.5
    # the refinement leaves the probability as it is
    assert np.array_equal(prob1, prob2) and np.array_equal(prob1, prob3)
    assert not np.array_equal(depth2, depth0) and not np.array_equal(depth3, depth0)
    assert not np.array_equal(depth3, depth2)
    # the local mean lies within one hypothesis step of the winner, the vertex within half
    # of the larger of the two steps beside it
    view = scene.views[3]
    steps = base.depth.hypotheses(torch.tensor([view.depth_min]), torch.tensor([view.depth_max]))[0]
    spacing = torch.diff(steps).max().item()
    assert np.abs(depth2 - depth0).max() <= spacing + 1e-4
    assert np.abs(depth3 - depth0).max() <= spacing / 2 + 1e-4


def test_auto_depths_follow_the_view_and_equal_the_fixed_count_they_resolve_to(run_scene):
    """``model.depth.num_depths=auto``: each view is swept with the D its epipolar shift asks
    for, which gives the maps of a run with that D fixed."""
    import numpy as np

    from model.hypotheses import AUTO_MIN_DEPTHS, DepthSampling
    from pipeline.scene.readers import read_scene

    scene = read_scene(run_scene[0])
    auto = ModelSection(estimator="planesweep",            # small views: quarter-pixel steps
                        depth=DepthSampling("auto", pixels_per_step=0.25, max_depths=256),
                        num_source_views=2, device="cpu", torch_threads=1)
    inferencer = inference.DepthInferencer(auto)
    batch = inference.view_batch(scene, 3, 2, inferencer.device)
    resolved = inference.view_sampling(auto.depth, batch).num_depths
    assert AUTO_MIN_DEPTHS < resolved < 256
    fixed = inference.DepthInferencer(ModelSection(
        estimator="planesweep", depth=DepthSampling(resolved), num_source_views=2, device="cpu",
        torch_threads=1))
    for got, expected in zip(inferencer.infer(scene, 3), fixed.infer(scene, 3)):
        np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("spacing", ["inverse_depth", "depth"])
def test_relative_depth_step_is_the_spacing_of_the_hypotheses_there(run_scene, spacing):
    import torch

    from model.hypotheses import DepthSampling
    from pipeline.scene.readers import read_scene

    scene = read_scene(run_scene[0])
    view = scene.views[2]
    config = ModelSection(depth=DepthSampling(64, spacing))
    hyp = DepthSampling(64, spacing).hypotheses(torch.tensor([view.depth_min], dtype=torch.float64),
                                                torch.tensor([view.depth_max], dtype=torch.float64))[0]
    i = 20
    expected = float((hyp[i + 1] - hyp[i]) / hyp[i])
    got = inference.relative_depth_step(scene, 2, config, float(hyp[i]))
    assert got == pytest.approx(expected, rel=0.02)


def test_lambda_from_depth_steps_keeps_more_points_the_more_steps_it_allows(run_scene, tmp_path):
    from pipeline.runner import run_pipeline
    from run_helpers import run_config

    kept = []
    for steps in (0.25, 4.0):    # the same depth maps, filtered again; no rasters needed
        summary = run_pipeline(run_scene[0], tmp_path / "out", run_config(
            "cluster.scheduler_address=synchronous", f"filter.dynamic_depth_steps={steps}",
            "dsm.enabled=false", "ortho.enabled=false"), restart_from="filter" if kept else None)
        assert summary.complete
        kept.append(summary.num_points)
    assert 0 < kept[0] < kept[1]


def test_passes_choose_the_coarse_to_fine_sweep_by_size(tmp_path, monkeypatch):
    """auto: two passes from 2 x coarse_size_px (768 px with the default 384), halved as often
    as the longest side stays >= coarse_size_px; single never; coarse_to_fine at least once;
    the plane sweep always sweeps once."""
    weights = tmp_path / "narrow.pt"
    weights.write_bytes(b"x")
    monkeypatch.setattr(inference, "DEFAULT_NARROW_WEIGHTS", weights)
    auto = ModelSection(passes="auto")
    assert inference.coarse_levels(ModelSection(), 1600, 1200) == 0        # the default: single
    assert inference.coarse_levels(auto, 384, 288) == 0
    assert inference.coarse_levels(auto, 767, 575) == 0
    assert inference.coarse_levels(auto, 768, 576) == 1
    assert inference.coarse_levels(auto, 1600, 1200) == 2
    assert inference.coarse_levels(ModelSection(passes="single"), 1600, 1200) == 0
    assert inference.coarse_levels(ModelSection(passes="coarse_to_fine"), 384, 288) == 1
    assert inference.coarse_levels(ModelSection(estimator="planesweep"), 1600, 1200) == 0
    # no narrow weights shipped: auto sweeps once; an explicit request stays an error
    monkeypatch.setattr(inference, "DEFAULT_NARROW_WEIGHTS", tmp_path / "absent.pt")
    assert inference.coarse_levels(auto, 768, 576) == 0
    with pytest.raises(FileNotFoundError, match="narrow-pass"):
        inference.narrow_checkpoint_path(ModelSection(passes="coarse_to_fine"))


def test_coarse_to_fine_depth_step_is_the_narrow_pass_spacing(run_scene):
    """The filter's lambda follows the final hypotheses: behind a coarse sweep of D planes (at
    half size), the narrow pass's step_ratio of its spacing."""
    from pipeline.scene.readers import read_scene

    scene = read_scene(run_scene[0])
    single = ModelSection(passes="single")
    two = ModelSection(passes="coarse_to_fine")
    index = next(i for i, v in enumerate(scene.views) if v.depth_min)
    depth = scene.views[index].depth_min * 1.5
    assert inference.relative_depth_step(scene, index, two, depth) == pytest.approx(
        0.5 * inference.relative_depth_step(scene, index, single, depth), rel=1e-12)


def test_a_second_process_loads_the_first_ones_compile(tmp_path, monkeypatch):
    """The compile lock: a process that finds it held waits for it (and then finds the
    graphs in the shared cache)."""
    import subprocess
    import sys
    import time

    import pipeline.compile_cache as cache

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    assert cache.inductor_cache_dir() == tmp_path     # (and torch's inductor is imported)
    holder = ("import time, pipeline.compile_cache as c\n"
              "with c.compile_turn('8x8x2'):\n"
              "    print('held', flush=True); time.sleep(2.0)\n")
    child = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True,
                             env={**__import__("os").environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path)})
    assert child.stdout.readline().strip() == "held"
    start = time.perf_counter()
    with cache.compile_turn("8x8x2") as waited:
        assert time.perf_counter() - start >= 0.5 and waited >= 0.5
    with cache.compile_turn("other") as waited:
        assert waited < 0.5          # another size: its own lock
    child.wait(timeout=30)
    assert (tmp_path / "d2hc-compile-8x8x2.lock").is_file()
