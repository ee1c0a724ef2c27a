"""The fast inference path (compiled step, bf16 convolutions, channels-last) against float32.

The accuracy test runs the shipped weights on a small synthetic survey, as ``d2hc run`` does;
the pieces the compiled step swaps in (four-tap gather, rational tanh, planes form of the view
gate) are checked against their eager counterparts directly.
"""

from __future__ import annotations

import logging

import pytest
import torch
import torch.nn.functional as F
from torch._dynamo.utils import counters

import model.inference as inference
import model.precision as precision
from model.cost import Residual1x1
from model.hypotheses import DepthSampling
from model.inference import SweepEngine
from model.layers import GroupNorm32, PointwiseConv2d, sigmoid, tanh
from model.precision import resolve_precision
from model.warping import BilinearTaps, bilinear_taps, gather_taps
from pipeline.checkpoints import DEFAULT_WEIGHTS, load_model
from pipeline.inference import view_batch
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene


@pytest.fixture(scope="module")
def survey_view(tmp_path_factory):
    """A central view of a small synthetic survey with its 4 best sources, and 64 hypotheses."""
    root = synthesize_scene(tmp_path_factory.mktemp("fast_path"), 6, size=(128, 96), seed=3)
    scene = read_scene(root)
    index = max(range(len(scene)), key=lambda i: len(scene.neighbor_indices(i, 4)))
    batch = view_batch(scene, index, 4, torch.device("cpu"))
    hyp = DepthSampling(64, "inverse_depth").hypotheses(batch.depth_min, batch.depth_max).float()
    return batch, hyp


def _estimate(engine, batch, hyp):
    return engine.estimate(batch.images, batch.K, batch.cam_from_world, hyp, 1, "parabola")


def test_fast_path_agrees_with_float32_within_one_depth_step(survey_view):
    """This machine's fast path (``auto``, compiled): bf16 where the CPU has AMX / AVX-512-bf16,
    compiled float32 elsewhere (an AVX2 CPU emulates bf16: slower than float32). Its warm-up's
    three planes compile every graph the full sweep runs, so a worker's first view compiles
    nothing more."""
    batch, hyp = survey_view
    reference = _estimate(SweepEngine(load_model(DEFAULT_WEIGHTS)[0]), batch, hyp)
    engine = SweepEngine(load_model(DEFAULT_WEIGHTS)[0], "auto", compile=True)
    planes = DepthSampling(3, "inverse_depth").hypotheses(batch.depth_min, batch.depth_max).float()
    engine.warm_up(batch.images, batch.K, batch.cam_from_world, planes, 1, "parabola")
    compiled = counters["frames"]["total"]
    fast = _estimate(engine, batch, hyp)
    assert counters["frames"]["total"] == compiled, "the sweep compiled graphs its warm-up did not"
    assert engine.compiled and engine.dtype == resolve_precision("auto", torch.device("cpu"))
    steps = torch.diff(hyp[0].double())
    index = torch.searchsorted(hyp[0].double(), reference.depth[0].double()).clamp(1, len(steps))
    off = (fast.depth[0].double() - reference.depth[0].double()).abs()
    assert (off <= steps[index - 1]).double().mean() >= 0.99
    assert (fast.prob - reference.prob).abs().mean() <= 0.02
    assert fast.depth.dtype == fast.prob.dtype == torch.float32


def test_a_failed_compile_falls_back_to_the_eager_step(survey_view, monkeypatch, caplog):
    batch, hyp = survey_view

    def broken_compile(fn, **kwargs):
        def compiled(*args):
            raise RuntimeError("no C++ compiler found")
        return compiled

    monkeypatch.setattr(inference.torch, "compile", broken_compile)
    engine = SweepEngine(load_model(DEFAULT_WEIGHTS)[0], "auto", compile=True)
    with caplog.at_level(logging.WARNING, logger="model.inference"):
        got = _estimate(engine, batch, hyp[:, :8])
    assert not engine.compiled and engine.dtype == torch.float32   # auto: fp32 when eager
    assert "no C++ compiler found" in caplog.text
    expected = _estimate(SweepEngine(load_model(DEFAULT_WEIGHTS)[0]), batch, hyp[:, :8])
    assert torch.equal(got.depth, expected.depth) and torch.equal(got.prob, expected.prob)


@pytest.mark.parametrize("capability, expected", [((9, 0), torch.bfloat16), ((8, 6), torch.bfloat16),
                                                  ((7, 5), torch.float16), ((6, 1), torch.float32)])
def test_auto_precision_on_cuda_follows_the_compute_capability(monkeypatch, capability, expected):
    monkeypatch.setattr(precision.torch.cuda, "get_device_capability", lambda device=None: capability)
    assert resolve_precision("auto", torch.device("cuda")) == expected
    assert resolve_precision("fp16", torch.device("cuda")) == torch.float16


@pytest.mark.parametrize("has_bf16, expected", [(True, torch.bfloat16), (False, torch.float32)])
def test_auto_precision_on_cpu_follows_the_instruction_set(monkeypatch, has_bf16, expected):
    monkeypatch.setattr(precision, "cpu_supports_bf16", lambda: has_bf16)
    assert resolve_precision("auto", torch.device("cpu")) == expected
    assert resolve_precision("fp32", torch.device("cpu")) == torch.float32
    assert resolve_precision("bf16", torch.device("cpu")) == torch.bfloat16


def test_fp16_on_cpu_and_unknown_precisions_are_rejected():
    with pytest.raises(ValueError, match="fp16 runs on CUDA only"):
        resolve_precision("fp16", torch.device("cpu"))
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("int8", torch.device("cpu"))


def test_eager_auto_precision_is_float32_and_contiguous():
    engine = SweepEngine(load_model(DEFAULT_WEIGHTS)[0], "auto", compile=False)
    assert engine.dtype == torch.float32
    assert all(p.is_contiguous() for p in engine.net.parameters())


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("border", [2, 3])
def test_four_tap_gather_equals_grid_sample(channels_last, border):
    g = torch.Generator().manual_seed(0)
    B, N, C, H, W = 2, 3, 5, 7, 9
    src = torch.randn(B, N, C, H, W, generator=g, dtype=torch.float64)
    if channels_last:
        src = src.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)
    # inside, on the border, one tap in, far outside (and NaN: outside), at integer pixels
    x = torch.rand(B, N, 40, generator=g, dtype=torch.float64) * (W + 3) - 2
    y = torch.rand(B, N, 40, generator=g, dtype=torch.float64) * (H + 3) - 2
    x[..., :6] = torch.tensor([0.0, W - 1.0, -0.5, 1e6, W - 0.25, float("nan")])
    y[..., :6] = torch.tensor([3.0, H - 1.0, 2.0, -1e6, -1.0, 1.0])
    taps = bilinear_taps(x, y, H, W, border)
    got = gather_taps(F.pad(src, (border,) * 4), taps)                   # (B, N, P, C)
    grid = torch.stack([x / (W - 1) * 2 - 1, y / (H - 1) * 2 - 1], -1).view(B * N, 1, 40, 2)
    expected = F.grid_sample(src.reshape(B * N, C, H, W), grid.nan_to_num(-2.0), mode="bilinear",
                             padding_mode="zeros", align_corners=True)
    assert torch.allclose(got, expected.view(B, N, C, 40).permute(0, 1, 3, 2), atol=1e-12)


def test_four_tap_gather_needs_a_border_and_has_gradients():
    with pytest.raises(ValueError, match="zero border"):
        bilinear_taps(torch.zeros(1, 1, 3), torch.zeros(1, 1, 3), 4, 5, border=1)
    g = torch.Generator().manual_seed(1)
    src = torch.randn(1, 2, 2, 8, 9, generator=g, dtype=torch.float64, requires_grad=True)
    x = torch.rand(1, 2, 6, generator=g, dtype=torch.float64) * 5.6 - 0.3
    y = torch.rand(1, 2, 6, generator=g, dtype=torch.float64) * 4.6 - 0.3
    index = bilinear_taps(x, y, 4, 5, border=2).index
    weight = bilinear_taps(x, y, 4, 5, border=2).weight.requires_grad_()
    assert torch.autograd.gradcheck(lambda s, w: gather_taps(s, BilinearTaps(index, w)),
                                    (src, weight), atol=1e-6)


def test_compiled_tanh_and_sigmoid_match_torch():
    x = torch.linspace(-40.0, 40.0, 200_001)
    fast_tanh, fast_sigmoid = torch.compile(tanh), torch.compile(sigmoid)
    assert (fast_tanh(x) - torch.tanh(x.double())).abs().max() < 1e-6
    assert (fast_sigmoid(x) - torch.sigmoid(x.double())).abs().max() < 1e-6
    assert torch.equal(tanh(x), torch.tanh(x))          # eagerly: torch's own


def test_planes_form_of_the_view_gate_equals_its_modules():
    torch.manual_seed(0)
    x = torch.randn(3, 4, 6, 7) * 2 + 0.5
    planes = list(x.unbind(1))
    norm = GroupNorm32(2, 4)
    torch.nn.init.normal_(norm.weight), torch.nn.init.normal_(norm.bias)
    assert torch.allclose(torch.stack(norm.forward_planes(planes), 1), norm(x), atol=1e-5)
    conv = PointwiseConv2d(4, 3)
    assert torch.allclose(torch.stack(conv.forward_planes(planes), 1), conv(x), atol=1e-5)
    residual = Residual1x1(4)
    assert torch.allclose(torch.stack(residual.forward_planes(planes), 1), residual(x), atol=1e-5)


@pytest.mark.slow   # compiling forward and backward: 5.5 min on a cold cache, 2 AVX2 cores
def test_compiled_training_forward_gives_the_eager_logits_and_gradients():
    """``SweepEngine.logits`` compiled (what ``d2hc train --set compile=true`` runs, opt-in)
    against the eager training forward, in float32: same logits, same gradients."""
    torch.manual_seed(0)
    eager_net = load_model(DEFAULT_WEIGHTS)[0].train()
    compiled_net = load_model(DEFAULT_WEIGHTS)[0].train()
    B, V, H, W = 2, 3, 16, 24
    images = torch.rand(B, V, 3, H, W)
    K = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]]).expand(B, V, 3, 3).clone()
    T = torch.eye(4).expand(B, V, 4, 4).clone()
    T[:, 1, 0, 3], T[:, 2, 1, 3] = 0.2, -0.15
    hyp = DepthSampling(4, "inverse_depth").hypotheses(torch.tensor([2.0, 3.0]),
                                                        torch.tensor([8.0, 6.0]))
    results = []
    for net, compile in ((eager_net, False), (compiled_net, True)):
        engine = SweepEngine(net, "fp32", compile=compile)
        logits = engine.logits(images, K, T, hyp)
        logits.logsumexp(dim=1).mean().backward()
        assert engine.compiled == compile
        results.append((logits.detach(), {n: p.grad for n, p in net.named_parameters()}))
    (eager_logits, eager_grads), (fast_logits, fast_grads) = results
    assert torch.allclose(fast_logits, eager_logits, atol=1e-4)
    for name, grad in eager_grads.items():
        assert torch.allclose(fast_grads[name], grad, rtol=1e-3, atol=1e-5), name
