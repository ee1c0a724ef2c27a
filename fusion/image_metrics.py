"""Image similarity metrics for orthophotos: mean absolute error and SSIM, with masks.

Images are (H, W, C) or (H, W) arrays in 0-255 units (uint8 or float); masks are (H, W) bool,
True where a pixel is evaluated (e.g. where both the orthophoto and its ground truth exist).

``ssim`` is the structural similarity of Wang, Bovik, Sheikh and Simoncelli (2004): local
means, variances and covariance under a Gaussian window of sigma 1.5 truncated to 11 x 11
pixels, ``C1 = (K1 L)^2`` and ``C2 = (K2 L)^2`` with K1 = 0.01, K2 = 0.03, L = 255. Colour
images get one SSIM map per channel and the channel maps are averaged (as scikit-image's
``channel_axis`` does), not converted to luminance first. The map is averaged over the pixels
whose whole 11 x 11 window lies inside the image and inside the mask: the mask (and the image
border) is eroded by the window radius of 5 pixels, so invalid pixels never enter a window,
whatever values they hold. Without a mask this is the "valid" SSIM of the paper's reference code
(the border of 5 pixels is left out).
"""

from __future__ import annotations

import cv2
import numpy as np

SSIM_SIGMA_PX = 1.5
SSIM_RADIUS_PX = 5
SSIM_K1, SSIM_K2 = 0.01, 0.03


def _check_pair(a, b, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float64 copies of ``a`` and ``b`` as (H, W, C) and the (H, W) bool mask (all True)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} and {b.shape}")
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    if a.ndim != 3:
        raise ValueError(f"images must be (H, W) or (H, W, C), got shape {a.shape}")
    if mask is None:
        mask = np.ones(a.shape[:2], bool)
    mask = np.asarray(mask)
    if mask.shape != a.shape[:2]:
        raise ValueError(f"mask {mask.shape} must match the images' (H, W) {a.shape[:2]}")
    return a, b, mask.astype(bool)


def mean_abs_error(a, b, mask=None) -> float:
    """Mean of ``|a - b|`` over the pixels in ``mask`` (all pixels when None) and all channels,
    in the images' units (0-255 for 8-bit images); NaN when the mask is empty."""
    a, b, mask = _check_pair(a, b, mask)
    if not mask.any():
        return float("nan")
    return float(np.abs(a[mask] - b[mask]).mean())


def ssim_map(a, b, data_range: float = 255.0) -> np.ndarray:
    """(H, W) SSIM of (H, W, C) or (H, W) images, averaged over channels; the values within
    ``SSIM_RADIUS_PX`` of the border use reflected pixels (``ssim`` leaves them out)."""
    a, b, _ = _check_pair(a, b, None)
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    size = (2 * SSIM_RADIUS_PX + 1,) * 2

    def blur(x):
        out = cv2.GaussianBlur(x, size, SSIM_SIGMA_PX, borderType=cv2.BORDER_REFLECT)
        return out.reshape(x.shape)

    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a * mu_a
    var_b = blur(b * b) - mu_b * mu_b
    cov = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * cov + c2)
    den = (mu_a * mu_a + mu_b * mu_b + c1) * (var_a + var_b + c2)
    return (num / den).mean(axis=2)


def ssim_support(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose SSIM window lies inside the image and inside ``mask``."""
    mask = np.asarray(mask, bool)
    r = SSIM_RADIUS_PX
    padded = np.pad(mask, r, constant_values=False).astype(np.uint8)
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return cv2.erode(padded, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)[r:-r, r:-r] > 0


def ssim(a, b, mask=None, data_range: float = 255.0) -> float:
    """Mean SSIM of images ``a`` and ``b`` over ``ssim_support(mask)`` (module doc); 1 for
    identical images, NaN when no pixel has its whole window inside the mask."""
    a, b, mask = _check_pair(a, b, mask)
    support = ssim_support(mask)
    if not support.any():
        return float("nan")
    return float(ssim_map(a, b, data_range)[support].mean())
