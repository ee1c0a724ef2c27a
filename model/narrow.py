"""Coarse-to-fine pieces: halved views for the coarse sweep, and the narrow pass's hypotheses.

The coarse-to-fine sweep (``model.inference.CoarseToFineEngine``) runs the full recurrent sweep on
views halved ``levels`` times, upsamples its depth to the input size, and then runs a narrow
pass at the input size that tests ``NarrowSampling.num_hypotheses`` depths per pixel around it.

Conventions: pixel centres at integer coordinates (as everywhere in ``model/``). Halving by a
2x2 mean maps input pixel x to coarse x / 2 - 1/4, so K's focal lengths halve and its
principal point becomes c / 2 - 1/4; upsampling back (bilinear, ``align_corners=False``) reads
the coarse map at exactly those coordinates. Narrow hypotheses are uniform in inverse depth,
centred on the coarse depth, ascending in depth (the order the recurrence steps through).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


def halve_views(images: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Views at half size by 2x2 means: images (B, V, 3, H, W) with H, W even -> (B, V, 3, H/2,
    W/2), and their K (B, V, 3, 3)."""
    B, V, C, H, W = images.shape
    if H % 2 or W % 2:
        raise ValueError(f"halve_views: {W}x{H} is not even")
    small = F.avg_pool2d(images.reshape(B * V, C, H, W), 2).view(B, V, C, H // 2, W // 2)
    return small, halved_cameras(K)


def halved_cameras(K):
    """A copy of K (..., 3, 3), torch or numpy, for views halved by ``halve_views``: focal
    lengths and principal point halved, the principal point then less 1/4."""
    K = K.clone() if isinstance(K, torch.Tensor) else K.copy()
    K[..., :2, :] *= 0.5
    K[..., :2, 2] -= 0.25
    return K


def upsample_depth(depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Depth (B, h, w) > 0 to (B, height, width) by bilinear interpolation of inverse depth
    (which is linear in the image along a plane); the inverse of ``halve_views``'s geometry."""
    inverse = F.interpolate(depth.reciprocal()[:, None], size=(height, width), mode="bilinear",
                            align_corners=False)
    return inverse[:, 0].reciprocal()


def inverse_depth_step(depth_hypotheses: torch.Tensor) -> torch.Tensor:
    """The mean spacing (B,) in inverse depth of ascending ``depth_hypotheses`` (B, D)."""
    first, last = depth_hypotheses[:, 0].double(), depth_hypotheses[:, -1].double()
    return ((first.reciprocal() - last.reciprocal()) / (depth_hypotheses.shape[1] - 1)).float()


@dataclass(frozen=True)
class NarrowSampling:
    """The narrow pass's depths per pixel: ``num_hypotheses`` steps of ``step_ratio`` times the
    coarse sweep's inverse-depth spacing, centred on the coarse depth."""

    num_hypotheses: int = 8
    """Depths tested per pixel (the pass costs this many full-resolution steps)."""
    step_ratio: float = 0.5
    """Their spacing in inverse depth, as a share of the coarse sweep's."""

    def __post_init__(self):
        if not 3 <= self.num_hypotheses <= 32:
            raise ValueError(f"narrow num_hypotheses must be in [3, 32], got {self.num_hypotheses}")
        if not 0 < self.step_ratio <= 2:
            raise ValueError(f"narrow step_ratio must be in (0, 2], got {self.step_ratio}")

    def _offsets(self, like: torch.Tensor) -> torch.Tensor:
        """(K,) inverse-depth offsets in steps, descending (so depths ascend)."""
        k = torch.arange(self.num_hypotheses, dtype=like.dtype, device=like.device)
        return (self.num_hypotheses - 1) / 2 - k

    def step(self, coarse_step: torch.Tensor) -> torch.Tensor:
        """Inverse-depth spacing (B,) of the narrow hypotheses for the coarse spacing (B,)."""
        return coarse_step * self.step_ratio

    def hypotheses(self, centre: torch.Tensor, coarse_step: torch.Tensor) -> torch.Tensor:
        """Depths (B, K, H, W), ascending along K, around ``centre`` (B, H, W) > 0. Where the
        window would reach zero or negative inverse depth it is shifted nearer, so that every
        hypothesis stays in front of the camera."""
        step = self.step(coarse_step).to(centre.dtype).view(-1, 1, 1, 1)
        half = (self.num_hypotheses - 1) / 2 * step
        inverse = torch.maximum(centre.reciprocal()[:, None], half + step / 2)
        return (inverse + self._offsets(centre).view(1, -1, 1, 1) * step).reciprocal()

    def bin_index(self, depth: torch.Tensor, hypotheses: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest of ``hypotheses`` (B, K, H, W) to ``depth`` (B, H, W) (0 = invalid), as
        (index (B, H, W) long, valid bool): valid where depth > 0 and within half a step of the
        window."""
        inverse = hypotheses.reciprocal()
        first, step = inverse[:, 0], inverse[:, 0] - inverse[:, 1]
        safe = torch.where(depth > 0, depth, torch.ones_like(depth))
        position = torch.round((first - safe.reciprocal()) / step)
        valid = (depth > 0) & (position >= 0) & (position <= self.num_hypotheses - 1)
        return position.clamp(0, self.num_hypotheses - 1).long(), valid
