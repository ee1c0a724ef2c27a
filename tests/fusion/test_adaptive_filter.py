"""The adaptive check: tolerances from each view's hypothesis step, probability and baselines.

Exact cases: nadir cameras 20 m above the plane z = 0 (every depth is 20 m), neighbours whose
depth maps are the truth scaled by (1 + delta), so every pixel's relative disagreement is delta.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fusion.consistency import FilterConfig, filter_depth
from fusion.reprojection import Neighbours, Pixels
from fusion.uncertainty import parallax_px, relative_depth_sigma, support_weight
from tests.fusion.analytic_scene import FOCAL_PX, HEIGHT, WIDTH, intrinsics

ALTITUDE = 20.0


def nadir(x: float, y: float) -> np.ndarray:
    """cam_from_world of a camera at (x, y, ALTITUDE) looking straight down (image x = world x)."""
    out = np.diag([1.0, -1.0, -1.0, 1.0])
    out[:3, 3] = -out[:3, :3] @ np.array([x, y, ALTITUDE])
    return out


def run(delta: float, centres, rel_step, prob: float | None = 1.0, **config):
    """Mask of the reference (at the origin) against neighbours at ``centres`` whose depth is
    off by relative ``delta``; returns the share of pixels kept among those all neighbours see."""
    K = intrinsics()
    ref = torch.full((HEIGHT, WIDTH), ALTITUDE, dtype=torch.float64)
    src = torch.full((len(centres), HEIGHT, WIDTH), ALTITUDE * (1 + delta), dtype=torch.float64)
    probs = None if prob is None else torch.full_like(ref, prob)
    cfg = FilterConfig(check="adaptive", prob_thresh=0.0, **config)
    result = filter_depth(ref, probs, K, nadir(0, 0), src, np.stack([K] * len(centres)),
                          np.stack([nadir(*c) for c in centres]), cfg, rel_step)
    # pixels every neighbour sees: the middle of the image for small offsets
    core = result.mask[HEIGHT // 2 - 10:HEIGHT // 2 + 10, WIDTH // 2 - 10:WIDTH // 2 + 10]
    return float(core.double().mean())


def test_sigma_is_steps_times_step_over_root_probability():
    sigma = relative_depth_sigma(torch.tensor([0.01, 0.01, 0.004]),
                                 torch.tensor([1.0, 0.25, 1.0]), 2.0, 0.5)
    assert torch.allclose(sigma, torch.tensor([0.02, 0.04, 0.008]))
    assert float(relative_depth_sigma(0.01, None, 3.0, 0.5)) == pytest.approx(0.03)


def test_parallax_is_focal_times_baseline_over_depth_and_predicts_the_pixel_error():
    K = intrinsics()
    neighbours = Neighbours(torch.full((2, HEIGHT, WIDTH), ALTITUDE * 1.002, dtype=torch.float64),
                            K, nadir(0, 0), np.stack([K, K]), np.stack([nadir(5, 0), nadir(0, 1)]))
    pixels = Pixels.of(torch.full((HEIGHT, WIDTH), ALTITUDE, dtype=torch.float64),
                       torch.zeros(HEIGHT, WIDTH, dtype=torch.bool).index_fill_(0, torch.tensor([36]), True))
    parallax = parallax_px(neighbours.epipoles, pixels.x, pixels.y, pixels.depth)
    expected = torch.tensor([FOCAL_PX * 5 / ALTITUDE, FOCAL_PX * 1 / ALTITUDE], dtype=torch.float64)
    assert torch.allclose(parallax[:, 48], expected)
    errors = neighbours.reproject(pixels, slice(0, 2), "bilinear", 0.01)
    seen = errors.reproj_error_px[:, 40:56]   # the middle of the row, inside both neighbours
    assert torch.allclose(seen, parallax[:, 40:56] * 0.002 / 1.002, rtol=1e-6)
    assert torch.allclose(errors.rel_depth_error[:, 40:56],
                          torch.full_like(seen, 0.002), rtol=1e-6)


def test_support_weight_saturates_at_one_and_zero_reference_counts_every_view():
    w = support_weight(torch.tensor([[10.0, 50.0]]), torch.tensor([0.01, 0.01]), 0.25)
    assert torch.allclose(w, torch.tensor([[0.4, 1.0]]))
    assert torch.equal(support_weight(torch.tensor([[0.1]]), torch.tensor([1e-3]), 0.0),
                       torch.ones(1, 1))


CENTRES = [(4.0, 0.0), (-4.0, 0.0), (0.0, 3.0)]


@pytest.mark.parametrize("delta, kept", [(0.8 * 2 * 0.005, 1.0), (1.2 * 2 * 0.005, 0.0)])
def test_disagreement_within_the_tolerance_of_the_views_step_is_kept(delta, kept):
    # tolerance 2 steps of 0.5 % = 1 %; the pixel error stays well below 1 px at this baseline
    assert run(delta, CENTRES, 0.005, adaptive_sigma_steps=2.0, adaptive_max_reproj_px=5.0) == kept


def test_the_same_error_passes_a_view_with_coarser_hypotheses_and_fails_a_finer_one():
    delta = 0.006
    assert run(delta, CENTRES, 0.004, adaptive_max_reproj_px=5.0) == 1.0   # tolerance 0.8 %
    assert run(delta, CENTRES, 0.002, adaptive_max_reproj_px=5.0) == 0.0   # tolerance 0.4 %


def test_low_probability_widens_the_tolerance():
    delta = 0.006   # step 0.2 %, 2 steps: 0.4 % at p = 1, 0.8 % at p = 0.25
    assert run(delta, CENTRES, 0.002, prob=1.0, adaptive_max_reproj_px=5.0) == 0.0
    assert run(delta, CENTRES, 0.002, prob=0.25, adaptive_max_reproj_px=5.0) == 1.0
    assert run(delta, CENTRES, 0.002, prob=0.25, adaptive_prob_power=0.0,
               adaptive_max_reproj_px=5.0) == 0.0


def test_a_view_needs_support_from_enough_neighbours():
    assert run(0.0, CENTRES[:2], 0.005, adaptive_min_support=2.0) == 1.0
    assert run(0.0, CENTRES[:1], 0.005, adaptive_min_support=2.0) == 0.0


def test_short_baselines_count_for_less_when_parallax_weighting_is_on():
    # tolerance 1 %; parallax 100 * B / 20 px per unit: B = 4 m moves 0.2 px, B = 0.4 m 0.02 px
    wide, short = [(4.0, 0.0), (-4.0, 0.0)], [(0.4, 0.0), (-0.4, 0.0)]
    weighting = dict(adaptive_parallax_px=0.1, adaptive_min_support=1.5)
    assert run(0.003, wide, 0.005, **weighting) == 1.0
    assert run(0.003, short, 0.005, **weighting) == 0.0
    assert run(0.003, short, 0.005, adaptive_min_support=1.5) == 1.0


def test_reprojection_cap_drops_wide_baseline_disagreements():
    # 0.8 % off through a 4 m baseline moves the point 100 * 4 / 20 * 0.008 / 1.008 = 0.16 px
    assert run(0.008, CENTRES[:2], 0.005, adaptive_max_reproj_px=0.1,
               adaptive_min_support=2.0) == 0.0
    assert run(0.008, CENTRES[:2], 0.005, adaptive_max_reproj_px=0.2,
               adaptive_min_support=2.0) == 1.0


def test_adaptive_check_needs_the_step_map():
    K = intrinsics()
    depth = torch.full((HEIGHT, WIDTH), ALTITUDE)
    with pytest.raises(ValueError, match="ref_rel_step"):
        filter_depth(depth, None, K, nadir(0, 0), depth[None], K[None], nadir(1, 0)[None],
                     FilterConfig(check="adaptive"))
