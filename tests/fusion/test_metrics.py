"""Depth and point-cloud metrics on cases with hand-computed answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fusion.metrics import cloud_metrics, depth_metrics, precision_recall_curve

SPACING = 0.01


def grid(n: int = 101) -> np.ndarray:
    """(n * n, 3) points on z = 0, spaced 1 cm over [0, 1] m."""
    xs = np.arange(n) * SPACING
    gx, gy = np.meshgrid(xs, xs)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


def test_depth_metrics_hand_computed():
    gt = torch.tensor([[10.0, 10.0, 10.0], [10.0, 10.0, 0.0]], dtype=torch.float64)
    pred = torch.tensor([[10.04, 9.92, 10.15], [10.3, 0.0, 5.0]], dtype=torch.float64)
    # Evaluated: rel errors 0.004, 0.008, 0.015, 0.03; (1, 1) lacks a prediction, (1, 2) a gt.
    out = depth_metrics(pred, gt)
    assert out["abs_rel"] == pytest.approx((0.004 + 0.008 + 0.015 + 0.03) / 4)
    assert out["within_0.5pct"] == 0.25
    assert out["within_1pct"] == 0.5
    assert out["within_2pct"] == 0.75
    assert out["kept_fraction"] == pytest.approx(4 / 5)
    assert (out["num_evaluated"], out["num_gt"]) == (4, 5)
    mask = np.array([[True, False, True], [False, True, True]])
    after = depth_metrics(pred.numpy(), gt.numpy(), mask)
    assert after["abs_rel"] == pytest.approx((0.004 + 0.015) / 2)
    assert after["kept_fraction"] == pytest.approx(2 / 5)
    assert after.keys() == out.keys()


def test_depth_metrics_on_nothing_is_nan_not_an_error():
    out = depth_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    assert math.isnan(out["abs_rel"]) and out["kept_fraction"] == 0.0


def test_shifted_cloud_gives_its_offset_and_the_expected_precision():
    gt = grid()
    offset = 0.05
    pred = gt + [0.0, 0.0, offset]
    out = cloud_metrics(pred, gt, taus=[0.04, 0.06])
    assert out["accuracy_mean"] == pytest.approx(offset, abs=1e-12)
    assert out["completeness_mean"] == pytest.approx(offset, abs=1e-12)
    assert out["overall_mean"] == pytest.approx(offset, abs=1e-12)
    below, above = out["per_tau"]
    # Below the offset nothing matches; above it, voxel means (voxel 3 cm) stay within
    # sqrt(0.05^2 + 0.021^2) = 0.054 of the ground truth.
    assert (below["precision"], below["recall"], below["f_score"]) == (0.0, 0.0, 0.0)
    assert (above["precision"], above["recall"], above["f_score"]) == (1.0, 1.0, 1.0)
    assert above["num_pred_downsampled"] < len(pred) / 4


def test_half_cloud_recall_and_completeness():
    gt = grid()
    pred = gt[gt[:, 0] < 0.495]                  # columns x = 0.00 .. 0.49
    tau = 0.015                                  # voxel 7.5 mm < spacing: no merging
    out = cloud_metrics(pred, gt, taus=[tau])
    (at_tau,) = out["per_tau"]
    assert at_tau["num_pred_downsampled"] == len(pred)
    assert at_tau["precision"] == 1.0
    assert at_tau["recall"] == pytest.approx(51 / 101)       # x <= 0.50 lies within 1.5 cm
    assert at_tau["f_score"] == pytest.approx(2 * (51 / 101) / (1 + 51 / 101))
    # GT column x = 0.49 + k cm is k cm from the prediction, k = 1..51.
    assert out["accuracy_mean"] == 0.0
    assert out["completeness_mean"] == pytest.approx(0.01 * (51 * 52 / 2) / 101, rel=1e-9)
    clipped = cloud_metrics(pred, gt, taus=[tau], max_dist=0.1)
    expected = 0.01 * (sum(range(1, 10)) + 0.1 / 0.01 * (51 - 9)) / 101
    assert clipped["completeness_mean"] == pytest.approx(expected, rel=1e-9)


def test_precision_recall_curve_steps_at_the_offset():
    gt = grid(41)
    pred = gt + [0.0, 0.0, 0.02]
    curve = precision_recall_curve(pred, gt, voxel_size=0.005, thresholds=[0.01, 0.019, 0.021])
    assert curve["precision"] == [0.0, 0.0, 1.0]
    assert curve["recall"] == [0.0, 0.0, 1.0]


def test_cloud_metrics_reject_bad_input():
    with pytest.raises(ValueError, match="taus"):
        cloud_metrics(grid(3), grid(3), taus=[])
    with pytest.raises(ValueError, match="pred_points"):
        cloud_metrics(np.zeros((0, 3)), grid(3), taus=[0.1])
