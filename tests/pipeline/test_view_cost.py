"""The start-up estimate of a view's cost (``pipeline.view_cost``) against the cost of really
inferring a view of that size, on this machine."""

from __future__ import annotations

import time

import pytest
import torch

from model.hypotheses import DepthSampling
from model.precision import resolve_precision
from pipeline.config import load_run_config
from pipeline.tensor_memory import peak_memory
from pipeline.view_cost import (TIME_PROBE_PX, _NetworkProbe, _synthetic_views,
                                describe_view_cost, estimate_line, measure_view_cost)

CPU = torch.device("cpu")


def _hypotheses(num_depths):
    ranges = [torch.tensor([r], dtype=torch.float64) for r in (2.0, 6.0)]
    return DepthSampling(num_depths=num_depths).hypotheses(*ranges).float()


def test_plane_sweep_estimate_matches_a_real_sweep():
    from model.planesweep import plane_sweep_depth

    model = load_run_config(None, ["model.estimator=planesweep"]).model
    width, height, depths = 320, 240, 32
    cost = measure_view_cost(model, width, height, 5, depths, threads=1)
    assert cost.probe == TIME_PROBE_PX["cpu"] and cost.compiled_s is None
    views = _synthetic_views(5, width, height, CPU)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode(), peak_memory(CPU) as memory:
            start = time.perf_counter()
            plane_sweep_depth(*views, _hypotheses(depths), model.planesweep)
            seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(previous)
    assert 0.5 < cost.eager_s / seconds < 2.0
    images = views[0].numel() * 4   # allocated before the sweep above, inside the estimate
    assert 0.9 < cost.peak_bytes / (memory["peak_bytes"] + images) < 1.3


def test_network_estimate_matches_an_eager_sweep_and_scales_for_compiling():
    model = load_run_config(None, ["model.estimator=network"]).model
    width, height, depths = 192, 144, 6
    cost = measure_view_cost(model, width, height, 3, depths, threads=1)
    probe = _NetworkProbe(model, CPU)
    views = _synthetic_views(3, width, height, CPU)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        start = time.perf_counter()
        probe.engine.estimate(*views, _hypotheses(depths), 1, "parabola")
        seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(previous)
    assert 0.5 < cost.eager_s / seconds < 2.0
    # model.compile: true; 5x with bf16 (AMX), 1.1x in compiled fp32 (AVX2)
    speedup = 5.0 if resolve_precision("auto", torch.device("cpu")) == torch.bfloat16 else 1.1
    assert cost.compiled_s == pytest.approx(cost.eager_s / speedup)
    assert cost.peak_bytes > probe.weight_bytes
    line = describe_view_cost(cost)
    assert line.startswith("estimate: about ") and "per view (network compiled" in line
    assert "GB of tensors, at 192x144, D=6, 3 views, on cpu with 1 torch thread" in line


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_no_estimate_for_a_device_this_machine_lacks(run_scene):
    from pipeline.scene.readers import read_scene

    config = load_run_config(None, ["model.device=cuda", "model.estimator=planesweep"])
    assert estimate_line(config, read_scene(run_scene[0])) == (
        "estimate: not available on this machine (model.device=cuda but no CUDA device is "
        "available)")
