"""Depth hypotheses, D chosen from the epipolar shift ("auto"), and the ground-truth bin of the
loss."""

import numpy as np
import pytest
import torch

from model.hypotheses import AUTO_MIN_DEPTHS, DepthSampling, epipolar_span_px
from model.loss import depth_classification_loss


def test_inverse_depth_hypotheses_are_uniform_in_inverse_depth_and_ascending():
    hyp = DepthSampling(5, "inverse_depth").hypotheses(torch.tensor([2.0]), torch.tensor([10.0]))
    inv = 1.0 / hyp[0]
    assert torch.allclose(inv, torch.linspace(0.5, 0.1, 5))
    assert torch.all(hyp[0, 1:] > hyp[0, :-1])
    assert hyp[0, 0].item() == pytest.approx(2.0) and hyp[0, -1].item() == pytest.approx(10.0)


def test_bin_index_is_nearest_hypothesis_and_marks_out_of_range_invalid():
    sampling = DepthSampling(5, "depth")
    dmin, dmax = torch.tensor([1.0]), torch.tensor([5.0])
    depth = torch.tensor([[[1.0, 2.4, 2.6, 5.4, 5.6, 0.0, 0.4]]])
    index, valid = sampling.bin_index(depth, dmin, dmax)
    assert index[0, 0, :5].tolist() == [0, 1, 2, 4, 4]
    assert valid[0, 0].tolist() == [True, True, True, True, False, False, False]


def test_loss_is_small_for_confident_correct_logits_and_ignores_invalid_pixels():
    sampling = DepthSampling(4, "depth")
    dmin, dmax = torch.tensor([1.0]), torch.tensor([4.0])
    gt = torch.tensor([[[2.0, 0.0]]])
    logits = torch.full((1, 4, 1, 2), -50.0)
    logits[0, 1, 0, 0] = 50.0    # correct bin for the valid pixel
    logits[0, 3, 0, 1] = 50.0    # the invalid pixel is "wrong" but must not count
    loss, stats = depth_classification_loss(logits, gt, dmin, dmax, sampling)
    assert loss.item() < 1e-6
    assert stats["bin_accuracy"].item() == 1.0 and stats["valid_share"].item() == 0.5
    wrong = logits.clone()
    wrong[0, 1, 0, 0], wrong[0, 2, 0, 0] = -50.0, 50.0
    assert depth_classification_loss(wrong, gt, dmin, dmax, sampling)[0].item() > 50


def _rectified_rig(focal: float, baselines: list[float], size=(640, 480)):
    """A reference camera at the origin and sources shifted by ``baselines`` along x: a pixel at
    depth Z moves by focal * b / Z between the reference and the source (exact)."""
    w, h = size
    K = np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])
    T = [np.eye(4)]
    for b in baselines:
        t = np.eye(4)
        t[0, 3] = -b                       # camera centre at x = b
        T.append(t)
    return np.stack([K] * len(T)), np.stack(T)


def test_epipolar_span_is_the_disparity_range_of_the_widest_baseline():
    K, T = _rectified_rig(500.0, [10.0, 20.0])
    span = epipolar_span_px(K, T, 50.0, 100.0, 640, 480)
    assert span == pytest.approx(500 * 20 * (1 / 50 - 1 / 100))          # 100 px


def test_auto_depths_give_one_pixel_steps_and_follow_the_image_size():
    sampling = DepthSampling("auto", "inverse_depth", pixels_per_step=1.0, max_depths=512)
    K, T = _rectified_rig(500.0, [20.0])
    d = sampling.resolved(epipolar_span_px(K, T, 50.0, 100.0, 640, 480))
    assert d.num_depths == 101
    hyp = d.hypotheses(torch.tensor([50.0], dtype=torch.float64),
                       torch.tensor([100.0], dtype=torch.float64))[0].numpy()
    step_px = np.abs(np.diff(500 * 20 / hyp))
    assert step_px.max() <= 1.0 + 1e-9
    K2, T2 = _rectified_rig(1000.0, [20.0], size=(1280, 960))        # the same survey, 2x size
    assert sampling.resolved(epipolar_span_px(K2, T2, 50.0, 100.0, 1280, 960)).num_depths == 201
    assert DepthSampling("auto", max_depths=128).resolved(200.0).num_depths == 128
    assert DepthSampling("auto").resolved(3.0).num_depths == AUTO_MIN_DEPTHS
    assert DepthSampling(96).resolved(1000.0).num_depths == 96        # fixed D stays
    with pytest.raises(ValueError, match="resolved per view"):
        sampling.hypotheses(torch.tensor([50.0]), torch.tensor([100.0]))
    with pytest.raises(ValueError, match="'auto' or in"):
        DepthSampling("many")
