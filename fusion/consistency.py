"""Multi-view consistency checks and per-view depth fusion (paper, section 5).

Three checks, each combined with the probability threshold ``prob_thresh`` (phi):

``dynamic`` (the paper): per neighbour j, ``c_ij = exp(-(xi_p + lambda * xi_d))`` (0 where j gives
    no reprojection); keep a pixel when ``C_geo = sum_j c_ij >= tau``. A neighbour is counted as
    *consistent* (it enters the fused depth and ``num_consistent``) when
    ``c_ij >= dynamic_min_view_consistency``, by default e^-1, i.e. ``xi_p + lambda * xi_d <= 1``.
    A kept pixel may thus have no consistent neighbour (many weak ones summing to tau); its fused
    depth is then its own.
``levels`` (the authors' released variant): level i (2..levels_max) passes neighbour j when
    ``xi_p < i * levels_pixel_step_px`` and ``xi_d < i * levels_rel_depth_step``; keep a pixel
    when for some i at least i neighbours pass level i. Consistent neighbours are those passing
    the loosest level (``levels_max``).
``fixed`` (MVSNet and most others): consistent when ``xi_p < fixed_pixel_thresh_px`` and
    ``xi_d < fixed_rel_depth_thresh``; keep when at least ``fixed_min_views`` are consistent.

For every check the fused depth of a kept pixel is the mean of its own depth and its consistent
neighbours' reprojected depths, and ``c_geo`` (with ``dynamic_lambda``) is reported as a
confidence. Source maps are used as given: blank out their low-probability pixels (depth 0)
before calling to exclude them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from fusion.reprojection import Reprojection, has_depth, reproject


@dataclass(frozen=True)
class FilterConfig:
    """How depth maps are filtered before fusion."""

    check: Literal["dynamic", "levels", "fixed"] = "dynamic"
    """Which multi-view consistency check to apply."""
    prob_thresh: float = 0.4
    """Drop reference pixels whose probability is below this (phi); unused without a map."""
    dynamic_lambda: float = 200.0
    """Weight of the relative depth error against the pixel error in c_ij (lambda)."""
    dynamic_tau: float = 1.8
    """Keep a pixel when C_geo = sum_j c_ij reaches this (tau)."""
    dynamic_min_view_consistency: float = math.exp(-1.0)
    """c_ij from which a neighbour counts as consistent (enters the fused depth)."""
    levels_max: int = 10
    """Levels 2..levels_max of the released check."""
    levels_pixel_step_px: float = 0.25
    """Level i allows a reprojection error below i times this many pixels."""
    levels_rel_depth_step: float = 1.0 / 1300.0
    """Level i allows a relative depth error below i times this."""
    fixed_pixel_thresh_px: float = 1.0
    """Fixed check: reprojection error below this many pixels."""
    fixed_rel_depth_thresh: float = 0.01
    """Fixed check: relative depth error below this."""
    fixed_min_views: int = 3
    """Fixed check: keep pixels consistent in at least this many neighbours."""
    sample_surface_rel_depth: float = 0.01
    """Sampling a neighbour's depth mixes only pixels within this relative depth of each other
    (``fusion.reprojection``): keeps depth edges and outlier pixels from blending in."""

    def __post_init__(self) -> None:
        if self.check not in ("dynamic", "levels", "fixed"):
            raise ValueError(f"FilterConfig.check must be 'dynamic', 'levels' or 'fixed', "
                             f"got {self.check!r}")
        for name in ("dynamic_lambda", "dynamic_tau", "levels_pixel_step_px",
                     "levels_rel_depth_step", "fixed_pixel_thresh_px", "fixed_rel_depth_thresh",
                     "sample_surface_rel_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FilterConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.prob_thresh <= 1:
            raise ValueError(f"FilterConfig.prob_thresh must be in [0, 1], got {self.prob_thresh}")
        if not 0 < self.dynamic_min_view_consistency <= 1:
            raise ValueError("FilterConfig.dynamic_min_view_consistency must be in (0, 1], "
                             f"got {self.dynamic_min_view_consistency}")
        if self.levels_max < 2:
            raise ValueError(f"FilterConfig.levels_max must be >= 2, got {self.levels_max}")
        if self.fixed_min_views < 1:
            raise ValueError(
                f"FilterConfig.fixed_min_views must be >= 1, got {self.fixed_min_views}")


@dataclass(frozen=True)
class Consistency:
    """Outcome of a check on reprojection errors.

    Fields: ``passes`` (H, W) bool (multi-view rule only, no probability), ``consistent``
    (N, H, W) bool, ``c_geo`` (H, W) sum of c_ij.
    """

    passes: torch.Tensor
    consistent: torch.Tensor
    c_geo: torch.Tensor


@dataclass(frozen=True)
class FilterResult:
    """Filtered reference view, all (H, W) on the input's device.

    Fields:
        mask: bool, pixels kept (depth, probability and multi-view check all pass).
        fused_depth: mean of own and consistent reprojected depths where kept, 0 elsewhere.
        c_geo: sum over neighbours of c_ij, every pixel (0 without depth).
        num_consistent: int32 number of consistent neighbours, every pixel.
    """

    mask: torch.Tensor
    fused_depth: torch.Tensor
    c_geo: torch.Tensor
    num_consistent: torch.Tensor


def check_consistency(reproj_error_px: torch.Tensor, rel_depth_error: torch.Tensor,
                      config: FilterConfig) -> Consistency:
    """Apply ``config.check`` to (N, H, W) errors (+inf where a neighbour gives nothing)."""
    if reproj_error_px.shape != rel_depth_error.shape or reproj_error_px.ndim != 3:
        raise ValueError("errors must both be (N, H, W), got "
                         f"{tuple(reproj_error_px.shape)} and {tuple(rel_depth_error.shape)}")
    c_ij = torch.exp(-(reproj_error_px + config.dynamic_lambda * rel_depth_error))
    c_ij = torch.nan_to_num(c_ij, nan=0.0)
    c_geo = c_ij.sum(dim=0)
    if config.check == "dynamic":
        passes = c_geo >= config.dynamic_tau
        consistent = c_ij >= config.dynamic_min_view_consistency
    elif config.check == "levels":
        passes = torch.zeros_like(c_geo, dtype=torch.bool)
        for level in range(2, config.levels_max + 1):
            at_level = ((reproj_error_px < level * config.levels_pixel_step_px)
                        & (rel_depth_error < level * config.levels_rel_depth_step))
            passes |= at_level.sum(dim=0) >= level
        consistent = at_level
    else:
        consistent = ((reproj_error_px < config.fixed_pixel_thresh_px)
                      & (rel_depth_error < config.fixed_rel_depth_thresh))
        passes = consistent.sum(dim=0) >= config.fixed_min_views
    return Consistency(passes=passes, consistent=consistent, c_geo=c_geo)


def fuse_depth(ref_depth: torch.Tensor, reprojection: Reprojection,
               consistent: torch.Tensor) -> torch.Tensor:
    """(H, W) mean of ``ref_depth`` and the reprojected depths of the ``consistent`` neighbours."""
    used = consistent & reprojection.valid
    total = ref_depth + torch.where(used, reprojection.reprojected_depth,
                                    torch.zeros_like(reprojection.reprojected_depth)).sum(dim=0)
    return total / (1 + used.sum(dim=0)).to(ref_depth.dtype)


def filter_depth(ref_depth: torch.Tensor, ref_prob: torch.Tensor | None, ref_K, ref_cam_from_world,
                 src_depths: torch.Tensor, src_K, src_cam_from_world,
                 config: FilterConfig = FilterConfig()) -> FilterResult:
    """Filter and fuse one reference depth map against its neighbours.

    Shapes: ``ref_depth`` (H, W), ``ref_prob`` (H, W) or None, ``ref_K`` (3, 3),
    ``ref_cam_from_world`` (4, 4), ``src_depths`` (N, Hs, Ws) (one size for all neighbours, see
    ``fusion.reprojection.stack_depth_maps``), ``src_K`` (N, 3, 3), ``src_cam_from_world``
    (N, 4, 4). Cameras may be numpy or torch; tensors come back on the depth's device and dtype.
    """
    if ref_prob is not None and ref_prob.shape != ref_depth.shape:
        raise ValueError(f"ref_prob must match ref_depth's shape {tuple(ref_depth.shape)}, "
                         f"got {tuple(ref_prob.shape)}")
    reprojection = reproject(ref_depth, ref_K, ref_cam_from_world, src_depths, src_K,
                             src_cam_from_world, config.sample_surface_rel_depth)
    result = check_consistency(reprojection.reproj_error_px, reprojection.rel_depth_error, config)
    mask = result.passes & has_depth(ref_depth)
    if ref_prob is not None:
        mask &= ref_prob >= config.prob_thresh
    consistent = result.consistent & reprojection.valid
    fused = fuse_depth(torch.where(mask, ref_depth, torch.zeros_like(ref_depth)), reprojection,
                       consistent & mask)
    return FilterResult(mask=mask,
                        fused_depth=torch.where(mask, fused, torch.zeros_like(fused)),
                        c_geo=result.c_geo,
                        num_consistent=consistent.sum(dim=0).to(torch.int32))
