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


def _agrees_within_2x(measure, tries: int = 3) -> list[float]:
    """Ratios estimate / real of ``measure()``'s (estimate, real) seconds, taken again (up to
    ``tries`` times) while out of 0.5-2: the cores are shared, and a neighbour's burst can slow
    either run of a pair. Fails when no pair agrees."""
    ratios = []
    for _ in range(tries):
        estimate, real = measure()
        ratios.append(estimate / real)
        if 0.5 < ratios[-1] < 2.0:
            return ratios
    pytest.fail(f"the estimate was off by more than 2x in each of {tries} tries: {ratios}")


def _one_thread(fn):
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn()
    finally:
        torch.set_num_threads(previous)


def test_plane_sweep_estimate_matches_a_real_sweep():
    from model.planesweep import plane_sweep_depth

    model = load_run_config(None, ["model.estimator=planesweep"]).model
    width, height, depths = 320, 240, 32
    views = _synthetic_views(5, width, height, CPU)
    costs, peaks = [], []

    def measure():
        costs.append(measure_view_cost(model, width, height, 5, depths, threads=1))

        def sweep():
            with torch.inference_mode(), peak_memory(CPU) as memory:
                start = time.perf_counter()
                plane_sweep_depth(*views, _hypotheses(depths), model.planesweep)
                seconds = time.perf_counter() - start
            peaks.append(memory["peak_bytes"])
            return seconds
        return costs[-1].eager_s, _one_thread(sweep)

    _agrees_within_2x(measure)
    cost = costs[0]
    assert cost.probe == TIME_PROBE_PX["cpu"] and cost.compiled_s is None
    images = views[0].numel() * 4   # allocated before the sweep above, inside the estimate
    assert 0.9 < cost.peak_bytes / (peaks[0] + images) < 1.3


def test_network_estimate_matches_an_eager_sweep_and_scales_for_compiling():
    model = load_run_config(None, ["model.estimator=network"]).model
    width, height, depths = 192, 144, 6
    probe = _NetworkProbe(model, CPU)
    views = _synthetic_views(3, width, height, CPU)
    costs = []

    def measure():
        costs.append(measure_view_cost(model, width, height, 3, depths, threads=1))

        def sweep():
            start = time.perf_counter()
            probe.engine.estimate(*views, _hypotheses(depths), 1, "parabola")
            return time.perf_counter() - start
        return costs[-1].eager_s, _one_thread(sweep)

    _agrees_within_2x(measure)
    cost = costs[-1]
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
