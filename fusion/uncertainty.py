"""Per-pixel depth uncertainty and per-neighbour parallax: the inputs of the ``adaptive`` check
(``fusion.consistency``), whose tolerances follow each view instead of one constant per scene.

Convention:
    Depth errors are relative (error / depth). A view's hypothesis spacing is its relative step
    ``rel_step`` = (spacing of neighbouring depth hypotheses at a depth) / that depth, (H, W) or
    one number. Epipoles are ``e = K_ref t`` (t: the neighbour's centre in the reference camera
    frame, OpenCV axes), as ``fusion.reprojection.Neighbours.epipoles`` holds them, (G, 3, 1).

Model: the winner-take-all depth of a pixel whose winning hypothesis has probability p is off by
about ``sigma = rel_step * max(p, p_floor) ** -prob_power`` (a sharp, confident distribution is
right to about a step; a flat one spreads over more). A neighbour j agreeing with the pixel to a
relative depth disagreement delta reprojects it ``parallax_ij * delta`` pixels away in the
reference (the closed form of ``fusion.reprojection``: xi_p = |1 - k| * parallax, where
parallax = ||(e_x - x e_z, e_y - y e_z)|| / |e_z - D|, about f * baseline / depth for a nadir
pair), so the baseline decides how much an agreement within ``sigma`` actually constrains.
"""

from __future__ import annotations

import torch

# Probabilities below this are read as this (a pixel that passed phi never has p = 0).
PROB_FLOOR = 0.05
# |e_z - D| is clamped to at least this share of D (a neighbour at the point's own depth along
# the reference axis, e_z = D, would divide by zero).
MIN_AXIAL_SHARE = 1e-6


def relative_depth_sigma(rel_step: torch.Tensor | float, prob: torch.Tensor | None,
                         sigma_steps: float, prob_power: float) -> torch.Tensor:
    """Tolerated relative depth disagreement per pixel: ``sigma_steps * rel_step *
    max(prob, PROB_FLOOR) ** -prob_power`` (``prob`` None: probability 1).

    Shapes: ``rel_step`` (P,) or a number, ``prob`` (P,) or None; returns (P,) (a 0-d tensor
    when both are scalars)."""
    sigma = torch.as_tensor(rel_step, dtype=prob.dtype if prob is not None else None) * sigma_steps
    if prob is None or prob_power == 0:
        return sigma
    return sigma * prob.clamp(min=PROB_FLOOR).pow(-prob_power)


def parallax_px(epipoles: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                depth: torch.Tensor) -> torch.Tensor:
    """Reference pixels moved per unit of relative depth disagreement with each neighbour.

    Shapes: ``epipoles`` (G, 3, 1), ``x``, ``y``, ``depth`` (P,) reference pixel coordinates and
    depths; returns (G, P). Zero baseline gives 0 (the neighbour cannot observe depth)."""
    ex, ey, ez = epipoles[:, 0], epipoles[:, 1], epipoles[:, 2]          # (G, 1) each
    spread = torch.hypot(ex - x * ez, ey - y * ez)
    axial = (ez - depth).abs().clamp_min(MIN_AXIAL_SHARE * depth)
    return spread / axial


def support_weight(parallax: torch.Tensor, tolerance: torch.Tensor,
                   reference_px: float) -> torch.Tensor:
    """How much one agreeing neighbour counts, in [0, 1]: ``min(1, parallax * tolerance /
    reference_px)``, the pixels an error of one tolerance moves in the reference over
    ``reference_px``. A short baseline, whose agreement an error of the tolerance barely
    moves, counts for less; ``reference_px`` 0: every agreeing neighbour counts 1.

    Shapes: ``parallax`` (G, P), ``tolerance`` (P,); returns (G, P)."""
    if reference_px <= 0:
        return torch.ones_like(parallax)
    return (parallax * tolerance).div_(reference_px).clamp_(max=1.0)
