"""Depth hypotheses and the ground-truth bin of the loss."""

import pytest
import torch

from model.hypotheses import DepthSampling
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
