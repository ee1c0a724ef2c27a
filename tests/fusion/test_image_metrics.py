"""Mean absolute error and SSIM: hand-computed values, identities, monotonicity, masks."""

from __future__ import annotations

import numpy as np
import pytest

from fusion.image_metrics import SSIM_K1, mean_abs_error, ssim, ssim_support


def textured(height=48, width=64, seed=0) -> np.ndarray:
    """(H, W, 3) uint8 smooth pattern plus fine noise."""
    ys, xs = np.mgrid[0:height, 0:width]
    base = 120 + 50 * np.sin(xs / 5.0)[..., None] * np.cos(ys / 7.0)[..., None] * [1, 0.8, 0.6]
    noise = np.random.default_rng(seed).normal(0, 10, (height, width, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def test_mean_abs_error_by_hand():
    a = np.zeros((2, 2, 3), np.uint8)
    b = a.copy()
    b[0, 0] = (3, 6, 9)        # |error| 6 on average over this pixel's channels
    b[1, 1] = (255, 255, 255)  # outside the mask below
    mask = np.array([[True, True], [True, False]])
    assert mean_abs_error(a, b, mask) == pytest.approx(18 / 9)
    assert mean_abs_error(a, b) == pytest.approx((18 + 765) / 12)
    assert mean_abs_error(b, a, mask) == mean_abs_error(a, b, mask)
    assert np.isnan(mean_abs_error(a, b, np.zeros((2, 2), bool)))


def test_ssim_of_an_image_with_itself_is_one():
    a = textured()
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert ssim(a[..., 0], a[..., 0]) == pytest.approx(1.0, abs=1e-12)


def test_ssim_of_constant_images_is_the_luminance_term():
    a = np.full((20, 20, 3), 100.0)
    b = np.full((20, 20, 3), 120.0)
    c1 = (SSIM_K1 * 255) ** 2
    # Zero variances: the contrast-structure factor is C2 / C2 = 1.
    expected = (2 * 100 * 120 + c1) / (100 ** 2 + 120 ** 2 + c1)
    assert ssim(a, b) == pytest.approx(expected, rel=1e-9)


def test_ssim_drops_monotonically_with_noise():
    a = textured().astype(np.float64)
    noise = np.random.default_rng(1).normal(0, 1, a.shape)
    scores = [ssim(a, a + sigma * noise) for sigma in (1, 3, 10, 30, 60)]
    assert all(x > y for x, y in zip(scores, scores[1:])), scores
    assert scores[0] > 0.98 and scores[-1] < 0.5, scores
    assert ssim(a, 255 - a) < 0  # inverted contrast


def test_ssim_ignores_pixels_outside_the_mask():
    a = textured()
    b = a.copy()
    b[:, 40:] = 0  # garbage in the right part
    mask = np.zeros(a.shape[:2], bool)
    mask[:, :40] = True
    assert ssim(a, b, mask) == pytest.approx(1.0, abs=1e-12)
    assert ssim(a, b) < 0.9
    support = ssim_support(mask)
    assert support[5:-5, 5:35].all() and not support[:, 35:].any() and not support[:5].any()
    assert np.isnan(ssim(a, b, np.eye(48, 64, dtype=bool)))  # no window fits a thin mask


def test_shape_errors_are_reported():
    with pytest.raises(ValueError, match="differ in shape"):
        ssim(np.zeros((10, 10, 3)), np.zeros((10, 11, 3)))
    with pytest.raises(ValueError, match="mask"):
        mean_abs_error(np.zeros((10, 10, 3)), np.zeros((10, 10, 3)), np.ones((5, 5), bool))
