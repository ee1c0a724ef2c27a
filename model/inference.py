"""Streaming depth inference: the per-depth step of DH-RMVSNet without holding the volume."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.network import DHRMVSNet
from model.streaming import StreamingArgmax


@dataclass(frozen=True)
class DepthEstimate:
    """Winner-take-all depth (B, H, W) and the winner's softmax probability (B, H, W)."""

    depth: torch.Tensor
    prob: torch.Tensor


@torch.inference_mode()
def estimate_depth(net: DHRMVSNet, images: torch.Tensor, K: torch.Tensor,
                   cam_from_world: torch.Tensor, depth_hypotheses: torch.Tensor,
                   prob_radius: int = 0, local_mean: bool = False) -> DepthEstimate:
    """Step through ``depth_hypotheses`` (B, D) keeping only LSTM state and a running arg-max.

    Peak memory is independent of D. Inputs as ``DHRMVSNet.forward``. ``prob_radius`` r: the
    probability is the softmax mass of the winner and the r hypotheses on each side of it
    (0: the winner's own, the paper's); ``local_mean``: the depth is the probability-weighted
    mean of those hypotheses instead of the winner's (``model.streaming``).
    """
    context = net.prepare(images, K, cam_from_world)
    states, winner = None, StreamingArgmax(prob_radius, local_mean)
    for i in range(depth_hypotheses.shape[1]):
        logit, states = net.step(context, depth_hypotheses[:, i], states)
        winner.update(logit, depth_hypotheses[:, i])
    depth, prob = winner.result()
    return DepthEstimate(depth=depth, prob=prob)
