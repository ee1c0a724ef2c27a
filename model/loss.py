"""Cross-entropy over depth bins against the one-hot ground-truth bin (paper §4.3)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from model.hypotheses import DepthSampling
from model.narrow import NarrowSampling


def depth_classification_loss(logits: torch.Tensor, gt_depth: torch.Tensor,
                              depth_min: torch.Tensor, depth_max: torch.Tensor,
                              sampling: DepthSampling) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Mean cross-entropy over valid pixels.

    logits: (B, D, H, W); gt_depth: (B, H, W) with 0 = invalid; depth_min/max: (B,).
    Returns (loss, stats) with stats ``valid_share`` and ``bin_accuracy`` (arg-max bin == GT bin).
    A batch without valid pixels gives a zero loss that still back-propagates.
    """
    if logits.shape[1] != sampling.num_depths:
        raise ValueError(f"logits have {logits.shape[1]} depths, sampling has {sampling.num_depths}")
    index, valid = sampling.bin_index(gt_depth, depth_min, depth_max)
    return _cross_entropy(logits, index, valid)


def _cross_entropy(logits: torch.Tensor, index: torch.Tensor, valid: torch.Tensor
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    log_prob = F.log_softmax(logits.float(), dim=1)
    nll = -log_prob.gather(1, index[:, None])[:, 0]
    count = valid.sum()
    loss = (nll * valid).sum() / count.clamp(min=1)
    with torch.no_grad():
        correct = (logits.argmax(dim=1) == index) & valid
        stats = {"valid_share": valid.float().mean(),
                 "bin_accuracy": correct.sum() / count.clamp(min=1)}
    return loss, stats


def narrow_classification_loss(logits: torch.Tensor, gt_depth: torch.Tensor,
                               hypotheses: torch.Tensor, sampling: NarrowSampling
                               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``depth_classification_loss`` for per-pixel hypotheses (B, K, H, W) (the narrow pass):
    the ground truth's bin is its nearest hypothesis; pixels whose ground truth lies outside
    their window (the coarse sweep missed it by more) carry no loss."""
    if logits.shape != hypotheses.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and hypotheses {tuple(hypotheses.shape)} differ")
    index, valid = sampling.bin_index(gt_depth, hypotheses)
    return _cross_entropy(logits, index, valid)
