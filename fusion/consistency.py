"""Multi-view consistency checks and per-view depth fusion (paper, section 5).

Three checks, each combined with the probability threshold ``prob_thresh`` (phi):

``dynamic`` (the paper): per neighbour j, ``c_ij = exp(-(xi_p + lambda * xi_d))`` (0 where j gives
    no reprojection); keep a pixel when ``C_geo = sum_j c_ij >= tau``. A neighbour is counted as
    *consistent* (it enters the fused depth and ``num_consistent``) when
    ``c_ij >= dynamic_min_view_consistency``, by default e^-1, i.e. ``xi_p + lambda * xi_d <= 1``.
    A kept pixel may thus have no consistent neighbour (many weak ones summing to tau); its fused
    depth is then its own.
    With ``dynamic_tau_scaling = "in_frame"`` tau is read as the sum meant for all N neighbours
    checked seeing the point: a pixel whose 3D point lies inside the images of only m of them
    (in front of the camera, where the sampler can read the map, whatever the depth there)
    needs ``C_geo >= tau * max(m, 1) / N``, i.e. the same mean c_ij per neighbour that could
    see it. The paper's rule assumes every neighbour can see the point (DTU, Tanks and Temples:
    neighbours around an object); in an aerial block a pixel lies inside half of its 10
    neighbours' images on average (measured on the bench's 16-view survey) and near the
    block's edge inside one to three, where with realistic depth noise C_geo cannot reach
    1.8 (a matching neighbour gives c_ij ~ 0.5 at 0.3 % noise, where the lambda = 200 of the
    paper's DTU setting weighs 0.42 % of depth difference like 0.84 px). Occlusion, missing
    depth and outliers in a neighbour do not lower the threshold.
``levels`` (the authors' released variant): level i (2..levels_max) passes neighbour j when
    ``xi_p < i * levels_pixel_step_px`` and ``xi_d < i * levels_rel_depth_step``; keep a pixel
    when for some i at least i neighbours pass level i. Consistent neighbours are those passing
    the loosest level (``levels_max``).
``fixed`` (MVSNet and most others): consistent when ``xi_p < fixed_pixel_thresh_px`` and
    ``xi_d < fixed_rel_depth_thresh``; keep when at least ``fixed_min_views`` are consistent.
``adaptive`` (tolerances from each view's depth uncertainty, ``fusion.uncertainty``): a pixel
    of relative hypothesis step r and probability p tolerates a relative depth disagreement
    ``t = adaptive_sigma_steps * r * max(p, 0.05) ** -adaptive_prob_power``; neighbour j is
    consistent when ``xi_d < t`` and ``xi_p < adaptive_max_reproj_px``, and then counts
    ``w_ij = min(1, parallax_ij * t / adaptive_parallax_px)`` (parallax_ij: reference pixels per
    unit of relative depth disagreement, from the baseline to j; 1 when adaptive_parallax_px is
    0); keep when ``sum_j w_ij >= adaptive_min_support``. The view's relative step map comes
    with the call (``ref_rel_step``), so the tolerance follows the depth range, D, the pixel's
    depth and its confidence rather than one constant per scene.

For every check the fused depth of a kept pixel is the mean of its own depth and its consistent
neighbours' reprojected depths, and ``c_geo`` (with ``dynamic_lambda``) is reported as a
confidence. Only candidate pixels (with depth and probability >= phi) are checked, as a
compacted set, in blocks of pixels and neighbours (``fusion.reprojection``); c_ij below e^-80
count as 0.
Source maps are used as given: blank out their low-probability pixels (depth 0) before calling
to exclude them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from fusion.reprojection import Neighbours, Pixels, check_inputs, has_depth, step
from fusion.uncertainty import parallax_px, relative_depth_sigma, support_weight

# exp(-cost) is evaluated for cost <= this only (larger costs give c_ij = 0): keeps c_ij out of
# the subnormal range, where the CPU's float arithmetic is ~50x slower.
MAX_COST = 80.0


@dataclass(frozen=True)
class FilterConfig:
    """How depth maps are filtered before fusion."""

    check: Literal["dynamic", "levels", "fixed", "adaptive"] = "dynamic"
    """Which multi-view consistency check to apply."""
    prob_thresh: float = 0.4
    """Drop reference pixels whose probability is below this (phi); unused without a map."""
    dynamic_lambda: float = 200.0
    """Weight of the relative depth error against the pixel error in c_ij (lambda)."""
    dynamic_tau: float = 1.8
    """Keep a pixel when C_geo = sum_j c_ij reaches this (tau)."""
    dynamic_min_view_consistency: float = math.exp(-1.0)
    """c_ij from which a neighbour counts as consistent (enters the fused depth)."""
    dynamic_tau_scaling: Literal["none", "in_frame"] = "none"
    """none: keep when C_geo >= tau (the paper). in_frame: a pixel inside the images of only m
    of the N neighbours checked needs tau * max(m, 1) / N (module doc)."""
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
    adaptive_sigma_steps: float = 2.0
    """Adaptive check: tolerated relative depth disagreement, in the pixel's hypothesis steps
    at probability 1."""
    adaptive_prob_power: float = 0.5
    """Adaptive check: the tolerance grows as probability ** -this (0: probability unused)."""
    adaptive_max_reproj_px: float = 1.0
    """Adaptive check: a consistent neighbour also reprojects within this many pixels."""
    adaptive_parallax_px: float = 0.0
    """Adaptive check: a consistent neighbour counts min(1, parallax * tolerance / this); 0:
    each counts 1."""
    adaptive_min_support: float = 1.0
    """Adaptive check: keep pixels whose consistent neighbours count at least this."""
    sampling: Literal["nearest", "bilinear"] = "bilinear"
    """How a neighbour's depth is read at a reprojected point: the nearest pixel, or bilinear
    over the surrounding pixels on the point's surface (``fusion.reprojection``)."""
    sample_surface_rel_depth: float = 0.01
    """Bilinear sampling uses only the pixels within this relative depth of the point's own
    depth in that neighbour: keeps depth edges and outlier pixels from blending in."""

    def __post_init__(self) -> None:
        for name, choices in (("check", ("dynamic", "levels", "fixed", "adaptive")),
                              ("dynamic_tau_scaling", ("none", "in_frame")),
                              ("sampling", ("nearest", "bilinear"))):
            if getattr(self, name) not in choices:
                raise ValueError(f"FilterConfig.{name} must be one of {choices}, "
                                 f"got {getattr(self, name)!r}")
        for name in ("dynamic_lambda", "dynamic_tau", "levels_pixel_step_px",
                     "levels_rel_depth_step", "fixed_pixel_thresh_px", "fixed_rel_depth_thresh",
                     "sample_surface_rel_depth", "adaptive_sigma_steps",
                     "adaptive_max_reproj_px", "adaptive_min_support"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FilterConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.prob_thresh <= 1:
            raise ValueError(f"FilterConfig.prob_thresh must be in [0, 1], got {self.prob_thresh}")
        if not 0 < self.dynamic_min_view_consistency <= 1:
            raise ValueError("FilterConfig.dynamic_min_view_consistency must be in (0, 1], "
                             f"got {self.dynamic_min_view_consistency}")
        if self.levels_max < 2:
            raise ValueError(f"FilterConfig.levels_max must be >= 2, got {self.levels_max}")
        if self.adaptive_prob_power < 0 or self.adaptive_parallax_px < 0:
            raise ValueError("FilterConfig.adaptive_prob_power and adaptive_parallax_px must be "
                             f">= 0, got {self.adaptive_prob_power}, {self.adaptive_parallax_px}")
        if self.fixed_min_views < 1:
            raise ValueError(
                f"FilterConfig.fixed_min_views must be >= 1, got {self.fixed_min_views}")

    @property
    def counts_in_frame(self) -> bool:
        """Whether the check needs the number of neighbours each point lies inside."""
        return self.check == "dynamic" and self.dynamic_tau_scaling == "in_frame"


def median_valid_depth(depth: torch.Tensor) -> float | None:
    """The median of the pixels of ``depth`` (H, W) that have one (> 0); None when none has."""
    valid = depth[depth > 0]
    return float(valid.median()) if len(valid) else None


def depth_steps_lambda(depth_steps: float, relative_step: float) -> float:
    """The dynamic check's lambda at which a relative depth error of ``depth_steps`` depth
    hypothesis steps (each ``relative_step`` of the depth: step / depth) costs as much as one
    pixel of reprojection error: 1 / (depth_steps * relative_step)."""
    return 1.0 / (depth_steps * relative_step)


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
        c_geo: sum over neighbours of c_ij at the candidate pixels (depth and probability
            >= phi), 0 elsewhere.
        num_consistent: int32 number of consistent neighbours at the candidate pixels, else 0.
    """

    mask: torch.Tensor
    fused_depth: torch.Tensor
    c_geo: torch.Tensor
    num_consistent: torch.Tensor


class Tally:
    """Running per-pixel sums of a check over neighbours, fed a block of neighbours at a time.

    ``like``: a tensor of the per-pixel shape, dtype and device (any shape S);
    ``num_neighbors``: N, how many neighbours will be added in all. ``add`` takes (G, *S) errors
    of G neighbours (+inf, or enormous, where a neighbour gives no reprojection) and returns
    their consistency, (G, *S) of 1.0 / 0.0. The adaptive check also takes each pixel's
    tolerance ``tolerance`` (*S, ``fusion.uncertainty.relative_depth_sigma``) and the pairs'
    ``parallax`` (G, *S, ``fusion.uncertainty.parallax_px``).
    """

    def __init__(self, config: FilterConfig, like: torch.Tensor, num_neighbors: int):
        self.config = config
        self.num_neighbors = num_neighbors
        self.c_geo = torch.zeros_like(like)
        self.num_consistent = torch.zeros_like(like)
        self.depth_sum = torch.zeros_like(like)
        self.num_in_frame = torch.zeros_like(like) if config.counts_in_frame else None
        self.support = torch.zeros_like(like) if config.check == "adaptive" else None
        if config.check == "levels":
            self.levels = torch.arange(2, config.levels_max + 1, dtype=like.dtype,
                                       device=like.device).reshape(-1, 1, *[1] * like.ndim)
            self.level_counts = torch.zeros((len(self.levels), *like.shape), dtype=like.dtype,
                                            device=like.device)

    def add(self, reproj_error_px: torch.Tensor, rel_depth_error: torch.Tensor,
            reprojected_depth: torch.Tensor | None = None, in_frame: torch.Tensor | None = None,
            at: slice = slice(None), tolerance: torch.Tensor | None = None,
            parallax: torch.Tensor | None = None) -> torch.Tensor:
        """Add G neighbours' (G, *S') errors of the pixels ``at`` (a slice of the first axis,
        S' its shape; all pixels by default)."""
        config = self.config
        cost = torch.add(reproj_error_px, rel_depth_error, alpha=config.dynamic_lambda)
        c_ij = cost.clamp_(max=MAX_COST).neg_().exp_().sub_(math.exp(-MAX_COST)).clamp_(min=0)
        self.c_geo[at] += _over_block(c_ij)
        if config.check == "dynamic":   # c_ij >= floor
            consistent = torch.rsub(step(torch.rsub(c_ij, config.dynamic_min_view_consistency)), 1)
        elif config.check == "levels":  # level i passes when ratio < i
            ratio = torch.maximum(reproj_error_px / config.levels_pixel_step_px,
                                  rel_depth_error / config.levels_rel_depth_step)
            self.level_counts[:, at] += step(self.levels - ratio).sum(dim=1)
            consistent = step(torch.rsub(ratio, float(config.levels_max)))
        elif config.check == "adaptive":
            if tolerance is None or parallax is None:
                raise ValueError("the adaptive check needs each pixel's tolerance and the "
                                 "pairs' parallax")
            ratio = torch.maximum(reproj_error_px / config.adaptive_max_reproj_px,
                                  rel_depth_error / tolerance)
            consistent = step(torch.rsub(ratio, 1.0))
            weight = support_weight(parallax, tolerance, config.adaptive_parallax_px)
            self.support[at] += _over_block(weight.mul_(consistent))
        else:
            ratio = torch.maximum(reproj_error_px / config.fixed_pixel_thresh_px,
                                  rel_depth_error / config.fixed_rel_depth_thresh)
            consistent = step(torch.rsub(ratio, 1.0))
        self.num_consistent[at] += _over_block(consistent)
        if reprojected_depth is not None and consistent.shape[0] == 1:
            self.depth_sum[at].addcmul_(consistent[0], reprojected_depth[0])
        elif reprojected_depth is not None:
            self.depth_sum[at] += (consistent * reprojected_depth).sum(dim=0)
        if self.num_in_frame is not None:
            if in_frame is None:
                raise ValueError("dynamic_tau_scaling = 'in_frame' needs in_frame")
            self.num_in_frame[at] += _over_block(in_frame)
        return consistent

    def passes(self) -> torch.Tensor:
        """Bool, the multi-view rule of ``config.check`` on the sums so far."""
        config = self.config
        if config.check == "dynamic":
            tau = config.dynamic_tau
            if self.num_in_frame is not None:   # tau * max(m, 1) / N
                n = max(self.num_neighbors, 1)
                return self.c_geo >= self.num_in_frame.clamp(1, n) * (tau / n)
            return self.c_geo >= tau
        if config.check == "levels":
            return (self.level_counts >= self.levels[:, 0]).any(dim=0)
        if config.check == "adaptive":
            return self.support >= config.adaptive_min_support
        return self.num_consistent >= config.fixed_min_views


def _over_block(values: torch.Tensor) -> torch.Tensor:
    """Sum of (G, ...) over its block of neighbours."""
    return values[0] if values.shape[0] == 1 else values.sum(dim=0)


def check_consistency(reproj_error_px: torch.Tensor, rel_depth_error: torch.Tensor,
                      config: FilterConfig, in_frame: torch.Tensor | None = None,
                      tolerance: torch.Tensor | None = None,
                      parallax: torch.Tensor | None = None) -> Consistency:
    """Apply ``config.check`` to (N, H, W) errors (+inf where a neighbour gives nothing).

    ``in_frame`` (N, H, W) bool: whether each pixel's point lies inside each neighbour's image;
    needed when ``config.dynamic_tau_scaling`` is ``in_frame``. ``tolerance`` (H, W) and
    ``parallax`` (N, H, W): the adaptive check's inputs (``fusion.uncertainty``).
    """
    if reproj_error_px.shape != rel_depth_error.shape or reproj_error_px.ndim != 3:
        raise ValueError("errors must both be (N, H, W), got "
                         f"{tuple(reproj_error_px.shape)} and {tuple(rel_depth_error.shape)}")
    if config.counts_in_frame and (in_frame is None or in_frame.shape != reproj_error_px.shape):
        raise ValueError("check_consistency: dynamic_tau_scaling = 'in_frame' needs in_frame of "
                         f"the errors' shape {tuple(reproj_error_px.shape)}")
    tally = Tally(config, reproj_error_px[0], num_neighbors=reproj_error_px.shape[0])
    consistent = tally.add(reproj_error_px, rel_depth_error,
                           in_frame=None if in_frame is None else in_frame.to(tally.c_geo.dtype),
                           tolerance=tolerance, parallax=parallax)
    return Consistency(passes=tally.passes(), consistent=consistent > 0, c_geo=tally.c_geo)


def filter_depth(ref_depth: torch.Tensor, ref_prob: torch.Tensor | None, ref_K, ref_cam_from_world,
                 src_depths: torch.Tensor, src_K, src_cam_from_world,
                 config: FilterConfig = FilterConfig(),
                 ref_rel_step: torch.Tensor | float | None = None) -> FilterResult:
    """Filter and fuse one reference depth map against its neighbours.

    Shapes: ``ref_depth`` (H, W), ``ref_prob`` (H, W) or None, ``ref_K`` (3, 3),
    ``ref_cam_from_world`` (4, 4), ``src_depths`` (N, Hs, Ws) (one size for all neighbours, see
    ``fusion.reprojection.stack_depth_maps``), ``src_K`` (N, 3, 3), ``src_cam_from_world``
    (N, 4, 4). Cameras may be numpy or torch; tensors come back on the depth's device and dtype.
    ``ref_rel_step``: the reference's relative hypothesis step, (H, W) or one number; needed by
    the adaptive check only.
    """
    check_inputs(ref_depth, src_depths)
    if ref_prob is not None and ref_prob.shape != ref_depth.shape:
        raise ValueError(f"ref_prob must match ref_depth's shape {tuple(ref_depth.shape)}, "
                         f"got {tuple(ref_prob.shape)}")
    neighbours = Neighbours(src_depths, ref_K, ref_cam_from_world, src_K, src_cam_from_world)
    candidate = has_depth(ref_depth)
    if ref_prob is not None:
        candidate &= ref_prob >= config.prob_thresh
    pixels = Pixels.of(ref_depth, candidate)
    tolerance = _adaptive_tolerance(config, ref_rel_step, ref_depth, ref_prob, candidate)
    tally = Tally(config, pixels.depth, num_neighbors=len(neighbours))
    for at, part in pixels.chunks():
        for block in neighbours.blocks(len(part)):
            pair = neighbours.reproject(part, block, config.sampling,
                                        config.sample_surface_rel_depth,
                                        with_in_frame=config.counts_in_frame)
            adaptive = {} if tolerance is None else {
                "tolerance": tolerance[at],
                "parallax": parallax_px(neighbours.epipoles[block], part.x, part.y, part.depth)}
            tally.add(pair.reproj_error_px, pair.rel_depth_error, pair.reprojected_depth,
                      pair.in_frame, at=at, **adaptive)
    keep = tally.passes()
    fused = (tally.depth_sum + pixels.depth).div_(tally.num_consistent + 1).mul_(keep)

    def scatter(values: torch.Tensor) -> torch.Tensor:   # pixels are in row-major order
        out = torch.zeros(ref_depth.shape, dtype=values.dtype, device=values.device)
        return out.masked_scatter_(candidate, values)

    return FilterResult(mask=scatter(keep), fused_depth=scatter(fused),
                        c_geo=scatter(tally.c_geo),
                        num_consistent=scatter(tally.num_consistent.to(torch.int32)))


def _adaptive_tolerance(config: FilterConfig, rel_step, ref_depth: torch.Tensor,
                        ref_prob: torch.Tensor | None, candidate: torch.Tensor
                        ) -> torch.Tensor | None:
    """The adaptive check's tolerance at the candidate pixels, (P,) in row-major order; None
    for the other checks."""
    if config.check != "adaptive":
        return None
    if rel_step is None:
        raise ValueError("filter_depth: the adaptive check needs ref_rel_step (the view's "
                         "relative hypothesis step)")
    step_map = torch.as_tensor(rel_step, dtype=ref_depth.dtype, device=ref_depth.device)
    if step_map.ndim:
        if step_map.shape != ref_depth.shape:
            raise ValueError(f"ref_rel_step must be a number or of ref_depth's shape "
                             f"{tuple(ref_depth.shape)}, got {tuple(step_map.shape)}")
        step_map = step_map[candidate]
    else:
        step_map = step_map.expand(int(candidate.sum()))
    prob = None if ref_prob is None else ref_prob[candidate]
    return relative_depth_sigma(step_map, prob, config.adaptive_sigma_steps,
                                config.adaptive_prob_power)
