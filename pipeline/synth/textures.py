"""Periodic noise tiles and mip-mapped texture lookup in metric surface coordinates.

Convention:
    A texture tile is an (n, n, 3) float32 array of linear albedo covering ``n * texel_m``
    metres in each direction and repeating with that period. Texel ``(i, j)`` (row i, column j)
    covers ``u in [j, j + 1) * texel_m``, ``v in [i, i + 1) * texel_m``. Mip level ``l`` averages
    2^l x 2^l texels. Lookups are deterministic functions of the surface coordinates (u, v) in
    metres and of the sample footprint, so every view sees the same pattern on a surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# cv2.remap handles maps with both sides below SHRT_MAX; lookups are reshaped to this width.
_REMAP_COLS = 4096


def fractal_noise(rng: np.random.Generator, size: int | tuple[int, int], cell_m: float,
                  wavelength_min_m: float, wavelength_max_m: float, slope: float = 1.0,
                  anisotropy: float = 1.0) -> np.ndarray:
    """Periodic band-limited noise with an amplitude spectrum ~ 1 / frequency^slope.

    Args:
        size: n or (rows, cols) samples; the result repeats with that period.
        cell_m: sample spacing in metres.
        wavelength_min_m, wavelength_max_m: the band kept (smooth roll-off outside).
        slope: 1 is the spectrum of natural images; larger is smoother.
        anisotropy: > 1 stretches features along the row axis (v) by that factor.
    Returns:
        (rows, cols) float32 with mean 0 and standard deviation 1 (zeros if the band is empty).
    """
    rows, cols = (size, size) if isinstance(size, int) else size
    white = rng.standard_normal((rows, cols), dtype=np.float32)
    fy = (np.fft.fftfreq(rows, d=cell_m) * anisotropy).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(cols, d=cell_m).astype(np.float32)[None, :]
    freq = np.hypot(fx, fy)
    freq[0, 0] = np.inf  # no constant term
    lo, hi = np.float32(1.0 / wavelength_max_m), np.float32(1.0 / wavelength_min_m)
    amplitude = freq ** np.float32(-slope)
    amplitude *= np.exp(np.float32(-0.5) * (np.maximum(freq - hi, 0) / (0.25 * hi)) ** 2)
    amplitude *= 1.0 - np.exp(np.float32(-0.5) * np.minimum(freq / lo, 1e3) ** 4)
    field = np.fft.irfft2(np.fft.rfft2(white) * amplitude, s=(rows, cols))
    std = field.std()
    return (field / std if std > 0 else field * 0).astype(np.float32)


def box_filtered_pulse(x: np.ndarray, period: float, duty: float, width: np.ndarray) -> np.ndarray:
    """Coverage in [0, 1] of the pulse train ``frac(x / period) < duty`` averaged over
    ``[x - width / 2, x + width / 2]`` (an anti-aliased stripe pattern)."""
    width = np.maximum(width, 1e-6)

    def integral(t):
        return np.floor(t / period) * duty * period + np.minimum(np.mod(t, period), duty * period)

    return np.clip((integral(x + 0.5 * width) - integral(x - 0.5 * width)) / width, 0.0, 1.0)


def _remap(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of (h, w, c) ``image`` at float pixel coordinates x, y (N,) -> (N, c)."""
    n = x.size
    rows = max(1, -(-n // _REMAP_COLS))
    cols = min(n, _REMAP_COLS) if n else 1
    mx, my = np.zeros(rows * cols, np.float32), np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(image, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


@dataclass(frozen=True, eq=False)
class MipTexture:
    """A periodic texture tile with its mip pyramid.

    ``levels[l]`` is (n / 2^l + 1, n / 2^l + 1, 3) float32: level l plus a copy of its first
    row and column, so that bilinear lookups wrap across the tile border.
    """

    levels: tuple[np.ndarray, ...]
    texel_m: float

    @classmethod
    def from_tile(cls, tile: np.ndarray, texel_m: float) -> "MipTexture":
        """Pyramid of (n, n, 3) ``tile`` (n a power of two) by 2x2 averaging, down to 1x1."""
        n = tile.shape[0]
        if tile.shape != (n, n, 3) or n & (n - 1):
            raise ValueError("texture tile must be (n, n, 3) with n a power of two, "
                             f"got {tile.shape}")
        levels, level = [], tile.astype(np.float32)
        while True:
            levels.append(np.pad(level, ((0, 1), (0, 1), (0, 0)), mode="wrap"))
            m = level.shape[0]
            if m == 1:
                break
            level = level.reshape(m // 2, 2, m // 2, 2, 3).mean(axis=(1, 3))
        return cls(tuple(levels), float(texel_m))

    @property
    def period_m(self) -> float:
        """Physical period of the pattern in metres."""
        return (self.levels[0].shape[0] - 1) * self.texel_m

    @property
    def mean_color(self) -> np.ndarray:
        """(3,) average albedo."""
        return self.levels[-1][:-1, :-1].reshape(-1, 3).mean(axis=0)

    def sample(self, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Trilinear (mip-mapped) albedo at surface coordinates (N,) for footprints (N,) -> (N, 3).

        The level is chosen so that one texel spans one footprint; footprints beyond the
        coarsest level return the tile's mean colour.
        """
        u_m, v_m = np.asarray(u_m, np.float64), np.asarray(v_m, np.float64)
        num_levels = len(self.levels)
        ratio = np.maximum(np.asarray(footprint_m, np.float32), 1e-9) / np.float32(self.texel_m)
        level = np.clip(np.log2(ratio), 0.0, num_levels - 1.0)
        base = np.minimum(level.astype(np.int64), max(num_levels - 2, 0))
        frac = (level - base).astype(np.float32)[:, None]
        out = np.empty((u_m.size, 3), np.float32)
        for lvl in np.flatnonzero(np.bincount(base, minlength=1)):
            sel = np.flatnonzero(base == lvl)
            colors = [self._sample_level(int(l), u_m[sel], v_m[sel])
                      for l in (lvl, min(lvl + 1, num_levels - 1))]
            out[sel] = colors[0] + frac[sel] * (colors[1] - colors[0])
        return out

    def _sample_level(self, level: int, u_m: np.ndarray, v_m: np.ndarray) -> np.ndarray:
        image = self.levels[level]
        n = image.shape[0] - 1
        size = self.texel_m * 2 ** level
        x = np.mod(u_m / size - 0.5, n)
        y = np.mod(v_m / size - 0.5, n)
        return _remap(image, x, y)


@dataclass(frozen=True, eq=False)
class MacroMap:
    """A non-periodic multi-channel field over a world rectangle, sampled bilinearly.

    ``values`` is (rows, cols, C) float32; sample (row i, col j) sits at world
    ``(x0 + j * cell_m, y0 + i * cell_m)``; outside the rectangle the border value repeats.
    """

    values: np.ndarray
    origin_xy: tuple[float, float]
    cell_m: float

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N, C) field values at world (x, y) (N,)."""
        px = (np.asarray(x, np.float64) - self.origin_xy[0]) / self.cell_m
        py = (np.asarray(y, np.float64) - self.origin_xy[1]) / self.cell_m
        return _remap(self.values, px, py)
