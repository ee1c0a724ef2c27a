"""Coarse-to-fine: the halved views' geometry, the upsampled depth, the narrow hypotheses, and
the two-pass engine against the single sweep on a synthetic survey."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.hypotheses import DepthSampling
from model.inference import CoarseToFineEngine, SweepEngine, pad_to_multiple
from model.loss import narrow_classification_loss
from model.narrow import NarrowSampling, halve_views, inverse_depth_step, upsample_depth
from model.streaming import ParabolaRefiner
from pipeline.checkpoints import DEFAULT_WEIGHTS, load_model
from pipeline.inference import coarse_cameras, coarse_size, view_batch
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene


def _camera(width=64, height=48, f=50.0):
    return torch.tensor([[f, 0.0, (width - 1) / 2 + 1.3], [0.0, 1.1 * f, (height - 1) / 2 - 0.7],
                         [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_halved_views_see_a_point_where_its_2x2_mean_puts_it():
    """A horizontal ramp I = x averaged over 2x2 blocks has value 2i + 1/2 at coarse pixel i;
    the halved K must map that full-size coordinate to coarse pixel i, and any 3D point to
    x / 2 - 1/4."""
    W, H = 64, 48
    ramp = torch.arange(W, dtype=torch.float64).expand(H, W)
    images = ramp.expand(1, 2, 3, H, W).clone()
    K = _camera(W, H).expand(1, 2, 3, 3)
    small, small_K = halve_views(images, K)
    assert small.shape == (1, 2, 3, H // 2, W // 2)
    i = torch.arange(W // 2, dtype=torch.float64)
    assert torch.allclose(small[0, 0, 0, 5], 2 * i + 0.5)
    point = torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64)
    full = K[0, 0] @ point
    coarse = small_K[0, 0] @ point
    assert torch.allclose(coarse[:2] / coarse[2], (full[:2] / full[2]) / 2 - 0.25)
    assert np.allclose(coarse_cameras(K.numpy(), 1), small_K.numpy())


def test_upsampled_inverse_depth_of_a_plane_is_exact_inside():
    """A plane's inverse depth is affine in the pixel coordinates: sampled at the coarse pixel
    centres (full-size coordinates 2i + 1/2) and upsampled, it is the full-size plane exactly,
    but for the outermost pixel (extrapolated there, clamped)."""
    H, W = 24, 32
    a, b, c = 0.002, -0.001, 0.25
    def plane(x, y):
        return 1.0 / (a * x + b * y + c)
    ys, xs = torch.meshgrid(torch.arange(H // 2, dtype=torch.float64),
                            torch.arange(W // 2, dtype=torch.float64), indexing="ij")
    coarse = plane(2 * xs + 0.5, 2 * ys + 0.5)[None]
    up = upsample_depth(coarse, H, W)[0]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                            torch.arange(W, dtype=torch.float64), indexing="ij")
    truth = plane(xs, ys)
    assert torch.allclose(up[1:-1, 1:-1], truth[1:-1, 1:-1], rtol=1e-12)


def test_narrow_hypotheses_are_uniform_in_inverse_depth_around_the_centre():
    sampling = NarrowSampling(num_hypotheses=8, step_ratio=0.5)
    centre = torch.tensor([[[10.0, 20.0]]])
    coarse_step = torch.tensor([0.004])
    hyp = sampling.hypotheses(centre, coarse_step)                     # (1, 8, 1, 2)
    assert hyp.shape == (1, 8, 1, 2)
    assert (hyp.diff(dim=1) > 0).all()                                 # ascending depth
    inverse = hyp.reciprocal()
    assert torch.allclose(-inverse.diff(dim=1), torch.tensor(0.002), rtol=1e-4)
    assert torch.allclose(inverse.mean(dim=1), centre.reciprocal(), rtol=1e-5)
    index, valid = sampling.bin_index(hyp[:, 5], hyp)
    assert (index == 5).all() and valid.all()
    far = 1.0 / (centre.reciprocal() - 0.0125)                         # 6.25 steps beyond
    assert not sampling.bin_index(far, hyp)[1].any()
    assert not sampling.bin_index(torch.zeros_like(centre), hyp)[1].any()


def test_narrow_window_stays_in_front_of_the_camera():
    """A centre so far that the window would reach inverse depth <= 0 is shifted nearer."""
    sampling = NarrowSampling(num_hypotheses=8, step_ratio=1.0)
    hyp = sampling.hypotheses(torch.tensor([[[1e6]]]), torch.tensor([0.01]))
    assert (hyp > 0).all() and torch.isfinite(hyp).all() and (hyp.diff(dim=1) > 0).all()


def test_narrow_loss_ignores_pixels_outside_their_window():
    sampling = NarrowSampling(num_hypotheses=4, step_ratio=1.0)
    hyp = sampling.hypotheses(torch.full((1, 1, 2), 10.0), torch.tensor([0.001]))
    gt = torch.stack([hyp[0, 2, 0, 0], torch.tensor(50.0)]).view(1, 1, 2)
    logits = torch.zeros(1, 4, 1, 2)
    logits[0, 2, 0, 0] = 10.0
    loss, stats = narrow_classification_loss(logits, gt, hyp, sampling)
    assert float(stats["bin_accuracy"]) == 1.0 and float(stats["valid_share"]) == 0.5
    assert float(loss) < 1e-3


def test_parabola_refinement_of_per_pixel_hypotheses_equals_the_planes_form():
    torch.manual_seed(0)
    planes = torch.linspace(2.0, 3.0, 6)[None]
    scores = torch.randn(6, 1, 4, 5)
    per_pixel = planes[:, :, None, None].expand(1, 6, 4, 5).contiguous()
    from model.streaming import StreamingArgmax
    results = []
    for hyp in (planes, per_pixel):
        winner, refiner = StreamingArgmax(), ParabolaRefiner()
        for i in range(6):
            value = hyp[:, i]
            winner.update(scores[i], value)
            refiner.update(scores[i], winner.best_index, i)
        results.append(refiner.refine(winner.best_index, hyp))
    assert torch.allclose(results[0], results[1])


def test_padding_repeats_the_last_row_and_column():
    images = torch.arange(2 * 3 * 6 * 5, dtype=torch.float32).view(1, 2, 3, 6, 5)
    padded = pad_to_multiple(images, 4)
    assert padded.shape == (1, 2, 3, 8, 8)
    assert torch.equal(padded[..., :6, :5], images)
    assert torch.equal(padded[..., 7, :5], images[..., 5, :])
    assert torch.equal(padded[..., :6, 7], images[..., :, 4])
    assert coarse_size(44, 36, 1) == (24, 20)


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """A central view of a small synthetic survey (at 160x120: a coarse sweep at 80x60)."""
    root = synthesize_scene(tmp_path_factory.mktemp("c2f"), 5, size=(160, 120), seed=11)
    scene = read_scene(root)
    index = max(range(len(scene)), key=lambda i: len(scene.neighbor_indices(i, 4)))
    from pipeline.image_io import read_depth_gt
    return view_batch(scene, index, 4, torch.device("cpu")), read_depth_gt(scene.views[index])


def _within(depth, gt, tolerance=0.01):
    valid = gt > 0
    return float((np.abs(depth[valid] - gt[valid]) <= tolerance * gt[valid]).mean())


def test_two_passes_track_the_single_sweep_and_cost_fewer_steps(survey):
    """The two passes with the shipped weights for both (the narrow ones, when shipped, are
    trained for it): depth at the input size, close to the single sweep's accuracy, with the
    coarse sweep on the halved views."""
    from pipeline.checkpoints import DEFAULT_NARROW_WEIGHTS

    batch, gt = survey
    planes = DepthSampling(32).hypotheses(batch.depth_min, batch.depth_max).float()
    single = SweepEngine(load_model(DEFAULT_WEIGHTS)[0]).estimate(
        batch.images, batch.K, batch.cam_from_world, planes, 1, "parabola")
    fine_weights = DEFAULT_NARROW_WEIGHTS if DEFAULT_NARROW_WEIGHTS.is_file() else DEFAULT_WEIGHTS
    engine = CoarseToFineEngine(SweepEngine(load_model(DEFAULT_WEIGHTS)[0]),
                                SweepEngine(load_model(fine_weights)[0]), NarrowSampling())
    two = engine.estimate(batch.images, batch.K, batch.cam_from_world, planes, 1, "parabola")
    assert two.depth.shape == two.prob.shape == single.depth.shape == (1, 120, 160)
    assert ((two.prob >= 0) & (two.prob <= 1)).all()
    within_single = _within(single.depth[0].numpy(), gt)
    within_two = _within(two.depth[0].numpy(), gt)
    assert within_two >= within_single - 0.03, (within_two, within_single)   # measured -0.008
    # and it is a real estimate, not the coarse depth echoed: it agrees with the truth better
    # than the coarse sweep's depth upsampled
    small, small_K = engine.coarse_views(batch.images, batch.K)
    coarse = SweepEngine(load_model(DEFAULT_WEIGHTS)[0]).estimate(
        small, small_K, batch.cam_from_world, planes, 1, "parabola")
    echoed = upsample_depth(coarse.depth, 120, 160)[0].numpy()
    print("within 1%: single", within_single, "two", within_two, "| within 0.25%: two",
          _within(two.depth[0].numpy(), gt, 0.0025), "echoed", _within(echoed, gt, 0.0025))
    assert _within(two.depth[0].numpy(), gt, 0.0025) > _within(echoed, gt, 0.0025)

def test_two_passes_run_on_sizes_that_do_not_halve_evenly(survey):
    batch, _ = survey
    images, K = batch.images[..., :116, :156], batch.K            # 156x116: not multiples of 8
    planes = DepthSampling(8).hypotheses(batch.depth_min, batch.depth_max).float()
    net = load_model(DEFAULT_WEIGHTS)[0]
    engine = CoarseToFineEngine(SweepEngine(net), SweepEngine(net), NarrowSampling(4))
    est = engine.estimate(images.contiguous(), K, batch.cam_from_world, planes, 1, "parabola")
    assert est.depth.shape == est.prob.shape == (1, 116, 156)
    assert torch.isfinite(est.depth).all() and (est.depth > 0).all()
    assert torch.allclose(inverse_depth_step(planes),
                          (1 / batch.depth_min - 1 / batch.depth_max).float() / 7)
