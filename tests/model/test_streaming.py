"""The streaming arg-max equals the full softmax, for ordinary and huge logits."""

import pytest
import torch

import model.hu_lstm as hu_lstm
from model.config import ModelConfig
from model.hypotheses import DepthSampling
from model.inference import estimate_depth
from model.network import DHRMVSNet
from model.streaming import ParabolaRefiner, StreamingArgmax


@pytest.mark.parametrize("scale", [1.0, 30.0, 1e4])
def test_streaming_matches_full_softmax(scale):
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 17, 5, 6, generator=g) * scale
    values = torch.linspace(1.0, 9.0, 17).expand(2, 17).contiguous()
    acc = StreamingArgmax()
    for i in range(17):
        acc.update(logits[:, i], values[:, i])
    value, prob = acc.result()
    full = torch.softmax(logits.double(), dim=1)
    best = full.argmax(dim=1)
    assert torch.equal(value, values[0][best])
    assert torch.allclose(prob.double(), full.max(dim=1).values, rtol=1e-5, atol=1e-7)
    assert torch.isfinite(prob).all()


@pytest.mark.parametrize("radius", [1, 2, 4])
@pytest.mark.parametrize("scale", [1.0, 30.0, 1e4])
def test_streaming_mass_around_the_winner_matches_full_softmax(radius, scale):
    """With a radius, the probability is the softmax mass of the winner and the ``radius``
    hypotheses on each side (fewer at the ends of the sweep)."""
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 13, 4, 5, generator=g) * scale
    logits[0, 0, 0, 0] = logits[0, :, 0, 0].max() + 1.0      # winner at the first step
    logits[0, 12, 0, 1] = logits[0, :, 0, 1].max() + 1.0     # winner at the last step
    values = torch.linspace(1.0, 9.0, 13).expand(2, 13).contiguous()
    acc = StreamingArgmax(radius=radius)
    for i in range(13):
        acc.update(logits[:, i], values[:, i])
    value, prob = acc.result()
    full = torch.softmax(logits.double(), dim=1)
    best = full.argmax(dim=1, keepdim=True)
    steps = torch.arange(13).view(1, -1, 1, 1)
    expected = (full * ((steps - best).abs() <= radius)).sum(dim=1)
    assert torch.equal(value, values[0][best[:, 0]])
    assert torch.allclose(prob.double(), expected, rtol=1e-5, atol=1e-7)
    assert (prob >= 1.0 / acc.sum_exp - 1e-6).all()    # never below the winner's own

    refined = StreamingArgmax(radius=radius, local_mean=True)
    for i in range(13):
        refined.update(logits[:, i], values[:, i])
    mean, prob_again = refined.result()
    window = full * ((steps - best).abs() <= radius)
    expected_mean = (window * values.view(2, 13, 1, 1)).sum(dim=1) / window.sum(dim=1)
    assert torch.allclose(mean.double(), expected_mean, rtol=1e-5)
    assert torch.equal(prob_again, prob)


def _refine(scores: torch.Tensor, hyp: torch.Tensor) -> torch.Tensor:
    """Stream ``scores`` (B, D, H, W) through StreamingArgmax + ParabolaRefiner."""
    winner, refiner = StreamingArgmax(), ParabolaRefiner()
    for i in range(scores.shape[1]):
        winner.update(scores[:, i], hyp[:, i])
        refiner.update(scores[:, i], winner.best_index, i)
    return refiner.refine(winner.best_index, hyp)


def test_parabola_refinement_finds_the_vertex_between_hypotheses():
    """Logits that are an exact parabola in the hypothesis index, peaking at a non-integer
    index c, are refined to the depth at c (hypotheses uniform in depth, so linear in index)."""
    hyp = torch.linspace(10.0, 20.0, 11)[None]                   # 1 m steps
    peaks = torch.tensor([3.0, 3.3, 4.49, 6.5 - 1e-3, 7.8]).view(1, 1, 1, -1)
    index = torch.arange(11.0).view(1, -1, 1, 1)
    logits = -2.5 * (index - peaks) ** 2 + 40.0
    refined = _refine(logits, hyp)
    assert torch.allclose(refined[0, 0], 10.0 + peaks.flatten(), atol=1e-4)


def test_parabola_refinement_keeps_the_winner_at_the_ends_of_the_sweep():
    hyp = torch.linspace(10.0, 20.0, 11)[None]
    index = torch.arange(11.0).view(1, -1, 1, 1)
    peaks = torch.tensor([-0.4, 10.3]).view(1, 1, 1, -1)       # outside the sampled range
    refined = _refine(-(index - peaks) ** 2, hyp)
    assert refined[0, 0].tolist() == [10.0, 20.0]


def test_streaming_per_pixel_values():
    acc = StreamingArgmax()
    logits = torch.tensor([[[0.0, 5.0]]]), torch.tensor([[[3.0, 1.0]]])
    vals = torch.tensor([[[10.0, 20.0]]]), torch.tensor([[[30.0, 40.0]]])
    for l, v in zip(logits, vals):
        acc.update(l, v)
    value, _ = acc.result()
    assert value.tolist() == [[[30.0, 20.0]]]


@pytest.mark.parametrize("min_band_pixels", [hu_lstm.MIN_BAND_PIXELS, 1])
def test_estimate_depth_equals_argmax_of_training_logits(monkeypatch, min_band_pixels):
    """Also with HU-LSTM's inference step in bands of 2 rows (the training path has none)."""
    monkeypatch.setattr(hu_lstm, "MIN_BAND_PIXELS", min_band_pixels)
    torch.manual_seed(0)
    net = DHRMVSNet(ModelConfig()).eval()
    B, V, H, W = 2, 3, 16, 20
    images = torch.rand(B, V, 3, H, W)
    K = torch.tensor([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]]).expand(B, V, 3, 3).clone()
    T = torch.eye(4).expand(B, V, 4, 4).clone()
    T[:, 1, 0, 3], T[:, 2, 1, 3] = 0.2, -0.15
    sampling = DepthSampling(num_depths=12, spacing="inverse_depth")
    hyp = sampling.hypotheses(torch.tensor([2.0, 3.0]), torch.tensor([8.0, 6.0]))
    logits = net(images, K, T, hyp).detach()    # with autograd: the training arithmetic
    est = estimate_depth(net, images, K, T, hyp)
    full = torch.softmax(logits, dim=1)
    expected_depth = torch.gather(hyp[:, :, None, None].expand_as(logits), 1, full.argmax(1, keepdim=True))[:, 0]
    assert torch.allclose(est.depth, expected_depth)
    assert torch.allclose(est.prob, full.max(dim=1).values, atol=1e-5)

    # parabola refinement: the vertex through the winner's and its neighbours' training logits
    refined = estimate_depth(net, images, K, T, hyp, refinement="parabola")
    best = full.argmax(1, keepdim=True)
    pick = lambda k: torch.gather(logits, 1, k.clamp(0, 11))[:, 0]
    left, centre, right = pick(best - 1), pick(best), pick(best + 1)
    inner = (best[:, 0] > 0) & (best[:, 0] < 11) & (left - 2 * centre + right < 0)
    offset = torch.where(inner, (left - right) / (2 * (left - 2 * centre + right)), 0.0).clamp(-0.5, 0.5)
    toward = torch.gather(hyp[:, :, None, None].expand_as(logits), 1,
                          (best + torch.where(offset >= 0, 1, -1)[:, None]).clamp(0, 11))[:, 0]
    expected_refined = expected_depth + offset.abs() * (toward - expected_depth)
    assert torch.allclose(refined.depth, expected_refined, rtol=1e-4)
    assert (refined.depth != est.depth).any()
    assert torch.equal(refined.prob, est.prob)
