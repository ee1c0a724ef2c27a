"""Streaming depth inference: the per-depth step of DH-RMVSNet without holding the volume."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.network import DHRMVSNet
from model.streaming import ParabolaRefiner, StreamingArgmax

REFINEMENTS = ("none", "local_mean", "parabola")
"""How ``estimate_depth`` reports depth below the hypothesis spacing (see its docstring)."""


@dataclass(frozen=True)
class DepthEstimate:
    """Winner-take-all depth (B, H, W) and the winner's softmax probability (B, H, W)."""

    depth: torch.Tensor
    prob: torch.Tensor


@torch.inference_mode()
def estimate_depth(net: DHRMVSNet, images: torch.Tensor, K: torch.Tensor,
                   cam_from_world: torch.Tensor, depth_hypotheses: torch.Tensor,
                   prob_radius: int = 0, refinement: str = "none") -> DepthEstimate:
    """Step through ``depth_hypotheses`` (B, D) keeping only LSTM state and a running arg-max.

    Peak memory is independent of D. Inputs as ``DHRMVSNet.forward``. ``prob_radius`` r: the
    probability is the softmax mass of the winner and the r hypotheses on each side of it
    (0: the winner's own, the paper's). ``refinement``: ``none`` reports the winner's depth;
    ``local_mean`` the probability-weighted mean depth of those 2r + 1 hypotheses;
    ``parabola`` the vertex of the parabola through the logits at the winner and its two
    neighbours (``model.streaming``).
    """
    if refinement not in REFINEMENTS:
        raise ValueError(f"refinement must be one of {REFINEMENTS}, got {refinement!r}")
    context = net.prepare(images, K, cam_from_world)
    states, winner = None, StreamingArgmax(prob_radius, refinement == "local_mean")
    refiner = ParabolaRefiner() if refinement == "parabola" else None
    for i in range(depth_hypotheses.shape[1]):
        logit, states = net.step(context, depth_hypotheses[:, i], states)
        winner.update(logit, depth_hypotheses[:, i])
        if refiner is not None:
            refiner.update(logit.float(), winner.best_index, i)
    depth, prob = winner.result()
    if refiner is not None:
        depth = refiner.refine(winner.best_index, depth_hypotheses).to(depth.dtype)
    return DepthEstimate(depth=depth, prob=prob)
