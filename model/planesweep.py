"""Classical plane-sweep depth: windowed ZNCC over the network's homography warps, WTA over depth.

The reference every trained model is measured against. For each fronto-parallel hypothesis the
source images are warped onto the reference with ``HomographyWarper`` (the network's warps),
each source view is scored against the reference by the zero-normalised cross-correlation
(ZNCC) over a square window, the scores are aggregated over the source views, and a streaming
arg-max (``StreamingArgmax``) keeps the winner: memory does not grow with D.

Score of source view n at reference pixel p and depth d (``window_score``):
    Omega(p) = the ``window_px`` x ``window_px`` square centred at p, clipped to the reference
    image; a sample q in Omega(p) counts for view n when its warped position has all four
    bilinear taps inside source n (a warped ones-mask is ~1). View n is *usable* at p when at
    least ``min_inside_fraction`` of Omega(p) counts. ZNCC over the counted samples (channels
    centred separately, then pooled: sum_c cov_c / sqrt(sum_c var_ref_c * sum_c var_src_c));
    0 where either window's standard deviation is below ``min_window_std`` (textureless).
    Intensities are first normalised per image and channel to zero mean, unit std, so
    ``min_window_std`` is in units of the image's contrast (and the result is exposure
    invariant per window and per image).
Aggregation over the usable views: their mean, or the mean of their best ``best_k`` scores
(robust to a view that is occluded); 0 where no view is usable. Window sums are separable box
filters (``box_sum``), so a step costs O(window_px) per pixel, not O(window_px^2).

Confidence (``confidence``), from the logits l_j = score_j / temperature in streaming form:
    "winner": the softmax over the D hypotheses taken at the winner, exactly the network's
        winner probability. It depends on how finely D samples the match: a clean peak spread
        over several hypotheses 0.1 px apart gets prob < 0.4 and is filtered out.
    "shift" (default): read exp(l) as a density over the image shift u (px) that sweeping the
        depth causes in the source views (the fastest-moving view), and report its mass within
        +-``confidence_radius_px`` of the winner: sum_near w_j e^l_j / sum_j w_j e^l_j, where
        w_j = |du/dd| x depth step is the shift hypothesis j stands for, u_j accumulates the
        w_j, and "near" is |u_j - u_win| <= radius, at most ``confidence_max_steps``
        hypotheses away (memory bound; finer sampling then under-states the mass). Equal to
        "winner" when hypotheses are more than the radius apart with equal w_j; about
        independent of D once they are finer than the texture, so one probability filter
        (phi = 0.4) works for D = 32 and D = 256 alike. k equal peaks give ~1/k; a flat response
        (textureless, or a linear ramp that matches everywhere) gives ~2 radius / (px swept).
        It speaks of the match in pixels: views with almost no parallax match "within a pixel"
        at every depth and get a high value (0 without any parallax); view selection avoids them.
    Depths at which no view is usable score 0 like an unmatched depth, so near the border of
    the views' overlap, where few depths are seen at all, an ambiguous texture is over-trusted.

Convention: as ``model.warping`` (K with integer pixel centres, cam_from_world 4x4 OpenCV axes,
view 0 the reference, depth = reference camera z); depth_hypotheses (B, D) ascending.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from model.inference import DepthEstimate
from model.network import check_views
from model.streaming import ParabolaRefiner, StreamingArgmax
from model.warping import HomographyWarper

_INSIDE_MASK = 1.0 - 1e-3     # warped ones-mask above this: all four bilinear taps inside
_COUNT_TOL = 1e-3             # slack on comparisons of sample counts (whole numbers)
_NORM_EPS = 1e-5
_LUMA = (0.299, 0.587, 0.114)  # Rec. 601 weights of R, G, B


@dataclass(frozen=True)
class PlaneSweepConfig:
    """Classical ZNCC plane sweep (``model.estimator=planesweep``)."""

    window_px: int = 7
    """Side of the square matching window in pixels (odd)."""
    aggregation: Literal["mean", "best_k"] = "best_k"
    """Combine source-view scores by their mean, or by the mean of the ``best_k`` best
    (default: one occluded or badly lit view does not veto a match)."""
    best_k: int = 2
    """Views kept by ``aggregation="best_k"`` (all usable views when fewer)."""
    grayscale: bool = True
    """Match Rec. 601 luma (default: cheaper, and colour adds little to ZNCC) or RGB pooled."""
    min_inside_fraction: float = 1.0
    """Share of the (image-clipped) window that must land inside a source view for it to vote;
    1.0 = the whole window (a partially seen window gives a noisy ZNCC)."""
    min_window_std: float = 0.01
    """Windows whose intensity std is below this (in units of the image std) score 0."""
    temperature: float = 0.05
    """Softmax temperature on the aggregated ZNCC (in [-1, 1]). 0.05: a non-matching depth
    (score ~0) weighs exp(-20) against a clean match (~1), and score noise of +-0.1 over
    hundreds of pixels of sweep stays far below the peak."""
    confidence: Literal["winner", "shift"] = "shift"
    """Softmax probability of the winning hypothesis, or the softmax mass within a pixel
    radius of the winner's match along the sweep (module docstring)."""
    confidence_radius_px: float = 1.0
    """Radius (source pixels) of ``confidence="shift"``: a match within 1 px counts as right."""
    confidence_max_steps: int = 8
    """Hypotheses on each side of the winner ``confidence="shift"`` looks at, at most."""
    refinement: Literal["none", "parabola"] = "none"
    """Winner-take-all depth (default), or a parabola through the scores at the winner and
    its two neighbouring hypotheses (sub-plane depth; the probability is unchanged)."""

    def __post_init__(self):
        for name, choices in (("aggregation", ("mean", "best_k")), ("confidence", ("winner", "shift")),
                              ("refinement", ("none", "parabola"))):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {list(choices)}, got {getattr(self, name)!r}")
        if self.window_px < 1 or self.window_px % 2 == 0:
            raise ValueError(f"window_px must be a positive odd integer, got {self.window_px}")
        if self.best_k < 1:
            raise ValueError(f"best_k must be >= 1, got {self.best_k}")
        if not 0.0 < self.min_inside_fraction <= 1.0:
            raise ValueError(f"min_inside_fraction must be in (0, 1], got {self.min_inside_fraction}")
        if self.min_window_std < 0.0:
            raise ValueError(f"min_window_std must be >= 0, got {self.min_window_std}")
        if self.temperature <= 0.0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.confidence_radius_px < 0.0:
            raise ValueError(f"confidence_radius_px must be >= 0, got {self.confidence_radius_px}")
        if self.confidence_max_steps < 0:
            raise ValueError(f"confidence_max_steps must be >= 0, got {self.confidence_max_steps}")


def prepare_intensities(images: torch.Tensor, grayscale: bool) -> torch.Tensor:
    """(B, V, 3, H, W) any dtype -> (B, V, C, H, W) float, C = 1 or 3, per image and channel
    zero mean and unit std (a flat image becomes all zeros)."""
    dtype = images.dtype if images.is_floating_point() else torch.float32
    x = images.to(dtype)
    if grayscale:
        luma = torch.tensor(_LUMA, dtype=dtype, device=x.device).view(1, 1, 3, 1, 1)
        x = (x * luma).sum(dim=2, keepdim=True)
    x = x - x.mean(dim=(-2, -1), keepdim=True)
    return x / (x.std(dim=(-2, -1), keepdim=True, unbiased=False) + _NORM_EPS)


def box_sum(x: torch.Tensor, window_px: int) -> torch.Tensor:
    """Sum over the window_px^2 square around each pixel, zeros outside: (..., H, W) -> same.

    Separable sums of shifted slices: O(window_px) per pixel, exact to rounding, and on CPUs
    ~4x faster than ``avg_pool2d`` (cumsum is faster still but loses float32 precision on long
    rows).
    """
    shape, r = x.shape, window_px // 2
    h, w = shape[-2:]
    if window_px == 1:
        return x
    padded = F.pad(x.reshape(-1, h, w), (r, r))
    rows = padded[..., :w] + padded[..., 1:1 + w]
    for k in range(2, window_px):
        rows += padded[..., k:k + w]
    padded = F.pad(rows, (0, 0, r, r))
    out = padded[..., :h, :] + padded[..., 1:1 + h, :]
    for k in range(2, window_px):
        out += padded[..., k:k + h, :]
    return out.reshape(shape)


def reference_sums(ref: torch.Tensor, window_px: int) -> torch.Tensor:
    """(B, C, H, W) normalised reference -> (B, 1 + 2C, H, W) window sums of [1, ref, ref^2]
    (the first channel is the size of the image-clipped window)."""
    return box_sum(torch.cat([torch.ones_like(ref[:, :1]), ref, ref * ref], dim=1), window_px)


def window_score(ref: torch.Tensor, ref_sums: torch.Tensor, warped: torch.Tensor,
                 inside: torch.Tensor, config: PlaneSweepConfig
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view ZNCC (B, N, H, W) and usability (B, N, H, W) bool (see module docstring).

    ref: (B, C, H, W) normalised reference; ref_sums: ``reference_sums(ref)``; warped:
    (B, N, C, H, W) warped sources; inside: (B, N, 1, H, W) 1 where a sample counts, else 0.
    """
    C, w = ref.shape[1], config.window_px
    r = ref[:, None]
    window = ref_sums[:, None, :1]                                  # (B, 1, 1, H, W)
    if config.min_inside_fraction < 1.0:
        # Partially seen windows: the reference statistics too over the counted samples only.
        wr, ws = inside * r, inside * warped
        sums = box_sum(torch.cat([inside, wr, wr * r, ws, ws * warped, wr * warped], dim=2), w)
        n, s_r, s_rr, s_s, s_ss, s_rs = sums.split([1] + [C] * 5, dim=2)
        support = n.clamp_min(1.0)
    else:
        # A usable view counts the whole window, where the reference's own sums apply.
        sums = box_sum(torch.cat([inside, warped, warped * warped, r * warped], dim=2), w)
        n, s_s, s_ss, s_rs = sums.split([1] + [C] * 3, dim=2)
        s_r, s_rr = ref_sums[:, None, 1:1 + C], ref_sums[:, None, 1 + C:]
        support = window
    mean_r, mean_s = s_r / support, s_s / support
    var_r = (s_rr / support - mean_r ** 2).clamp_min(0).sum(dim=2)
    var_s = (s_ss / support - mean_s ** 2).clamp_min(0).sum(dim=2)
    cov = (s_rs / support - mean_r * mean_s).sum(dim=2)
    min_var = C * config.min_window_std ** 2
    textured = (var_r > min_var) & (var_s > min_var)
    denom = torch.where(textured, var_r * var_s, torch.ones_like(var_r)).sqrt()
    zncc = torch.where(textured, cov / denom, torch.zeros_like(cov)).clamp(-1.0, 1.0)
    usable = (n >= config.min_inside_fraction * window - _COUNT_TOL)[:, :, 0]
    return zncc, usable


def aggregate_views(zncc: torch.Tensor, usable: torch.Tensor, config: PlaneSweepConfig
                    ) -> torch.Tensor:
    """(B, N, H, W) per-view scores and usability -> (B, H, W) aggregated score, 0 if no view."""
    if config.aggregation == "best_k" and config.best_k < zncc.shape[1]:
        # k rounds of "take the best, then remove it": faster than topk over a short dim.
        ranked = torch.where(usable, zncc, torch.full_like(zncc, -2.0))
        total = torch.zeros_like(zncc[:, 0])
        count = torch.zeros_like(total)
        for i in range(config.best_k):
            best, index = ranked.max(dim=1, keepdim=True)
            keep = best[:, 0] > -2.0
            total, count = total + torch.where(keep, best[:, 0], 0.0), count + keep
            if i + 1 < config.best_k:
                ranked = ranked.scatter(1, index, -2.0)
    else:
        total = torch.where(usable, zncc, torch.zeros_like(zncc)).sum(1)
        count = usable.sum(1).to(total.dtype)
    return total / count.clamp_min(1)


def shift_speed_px(warper: HomographyWarper, depth: torch.Tensor) -> torch.Tensor:
    """|d u / d depth| (B, H, W): source-pixel shift per unit of depth at ``depth`` (B,), the
    largest over the source views; 0 where the point is behind a source camera."""
    rays, offset = warper.rays, warper.offset[..., 0]            # (B, N, 3, HW), (B, N, 3)
    d = depth.to(rays.dtype).view(-1, 1, 1)
    z = rays[:, :, 2] * d + offset[:, :, 2:3]
    # u = (a d + b) / (c d + e) per coordinate  ->  du/dd = (a e - b c) / (c d + e)^2
    num = rays[:, :, :2] * offset[:, :, 2:3, None] - offset[:, :, :2, None] * rays[:, :, 2:3]
    speed = (num[:, :, 0] ** 2 + num[:, :, 1] ** 2).sqrt() / z.clamp_min(1e-12) ** 2
    speed = torch.where(z > 1e-6, speed, torch.zeros_like(speed))
    return speed.amax(dim=1).view(-1, warper.height, warper.width)


class _PeakMass:
    """Streaming share of the w-weighted softmax mass near the running winner.

    ``update(logit, width)`` per step j with (B, H, W) tensors: width w_j >= 0, position
    u_j = u_{j-1} + (w_{j-1} + w_j) / 2. ``result()`` = sum_near w_j e^l_j / sum_j w_j e^l_j,
    near = |u_j - u_win| <= radius and |j - win| <= max_steps; 0 where all widths are 0. The
    last ``max_steps`` steps are kept for the near side before a new winner: memory O(max_steps).
    """

    def __init__(self, radius: float, max_steps: int):
        self.radius, self.max_steps = radius, max_steps
        self.recent = None           # ring buffer (3, max_steps, B, H, W): logit, width, position
        self.step = 0
        self.max = self.total = self.near = None
        self.position = self.width = self.best_position = self.best_step = None

    def update(self, logit: torch.Tensor, width: torch.Tensor) -> None:
        if self.max is None:
            self.max, self.total, self.near = logit, width, width
            self.position = self.best_position = torch.zeros_like(logit)
            self.best_step = torch.zeros_like(logit, dtype=torch.long)
            self.recent = torch.zeros((3, self.max_steps) + logit.shape, dtype=logit.dtype,
                                      device=logit.device)
            self.recent[0] = -torch.inf                 # empty slots: weight 0, logit -inf
        else:
            position = self.position + (self.width + width) / 2
            new = logit > self.max
            l_k, w_k, u_k = self.recent                 # used only where this step is the winner
            close = position - u_k <= self.radius
            before = (w_k * torch.exp((l_k - logit).clamp_max(0)) * close).sum(0)
            after = (position - self.best_position <= self.radius) & \
                (self.step - self.best_step <= self.max_steps)
            near = self.near + torch.where(after, width * torch.exp(logit - self.max), 0.0)
            new_max = torch.maximum(self.max, logit)
            self.total = self.total * torch.exp(self.max - new_max) + width * torch.exp(logit - new_max)
            self.near = torch.where(new, width + before, near)
            self.best_position = torch.where(new, position, self.best_position)
            self.best_step = torch.where(new, torch.full_like(self.best_step, self.step), self.best_step)
            self.max, self.position = new_max, position
        if self.max_steps:
            slot = self.step % self.max_steps
            self.recent[0, slot], self.recent[1, slot], self.recent[2, slot] = logit, width, self.position
        self.width = width
        self.step += 1

    def result(self) -> torch.Tensor:
        ok = self.total > 0
        return torch.where(ok, self.near / torch.where(ok, self.total, 1.0), 0.0).clamp(0.0, 1.0)


def _check_inputs(images, K, cam_from_world, depth_hypotheses) -> None:
    check_views(images, K, cam_from_world)
    B = images.shape[0]
    if depth_hypotheses.ndim != 2 or depth_hypotheses.shape[0] != B or depth_hypotheses.shape[1] < 2:
        raise ValueError(f"depth_hypotheses must be (B={B}, D), got {tuple(depth_hypotheses.shape)}")


@torch.inference_mode()
def plane_sweep_depth(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                      depth_hypotheses: torch.Tensor, config: PlaneSweepConfig = PlaneSweepConfig()
                      ) -> DepthEstimate:
    """Depth (B, H, W) and confidence in [0, 1] (B, H, W) by a streaming ZNCC plane sweep.

    images (B, V, 3, H, W) with view 0 the reference, any dtype (float64 images are matched in
    float64, others in float32; depth and prob come out float32 like the network's); K
    (B, V, 3, 3); cam_from_world (B, V, 4, 4); depth_hypotheses (B, D) ascending, D >= 2.
    Device from the inputs. Memory is O(V H W + confidence_max_steps H W), independent of D.
    """
    _check_inputs(images, K, cam_from_world, depth_hypotheses)
    B, V, _, H, W = images.shape
    x = prepare_intensities(images, config.grayscale)
    ref, src = x[:, 0], x[:, 1:]
    src_with_mask = torch.cat([src, torch.ones_like(src[:, :, :1])], dim=2)
    ref_sums = reference_sums(ref, config.window_px)
    warper = HomographyWarper(K, cam_from_world, H, W, dtype=x.dtype)
    depth_steps = torch.gradient(depth_hypotheses.double(), dim=1)[0].abs()      # (B, D)
    shift = config.confidence == "shift"
    winner = StreamingArgmax()
    mass = _PeakMass(config.confidence_radius_px, config.confidence_max_steps) if shift \
        else _PeakMass(radius=0.0, max_steps=0)
    refiner = ParabolaRefiner() if config.refinement == "parabola" else None
    for i in range(depth_hypotheses.shape[1]):
        depth = depth_hypotheses[:, i]
        warped = warper(src_with_mask, depth)
        inside = (warped[:, :, -1:] > _INSIDE_MASK).to(x.dtype)
        zncc, usable = window_score(ref, ref_sums, warped[:, :, :-1], inside, config)
        score = aggregate_views(zncc, usable, config)
        logit = (score / config.temperature).float()
        winner.update(logit, depth)
        if shift:
            step_px = depth_steps[:, i].view(-1, 1, 1).to(x.dtype)
            mass.update(logit, (shift_speed_px(warper, depth) * step_px).float())
        else:
            mass.update(logit, torch.ones_like(logit))
        if refiner is not None:
            refiner.update(score, winner.best_index, i)
    depth, _ = winner.result()
    prob = mass.result()
    if refiner is not None:
        depth = refiner.refine(winner.best_index, depth_hypotheses).to(depth.dtype)
    return DepthEstimate(depth=depth, prob=prob)
