"""Differentiable homography warping of source feature maps onto reference depth planes.

Convention:
    Cameras are given as K (3x3, integer pixel centres) and cam_from_world (4x4, OpenCV axes).
    A reference pixel (x, y) at depth d (reference camera z) lies at X_ref = d K_ref^-1 (x, y, 1).
    In a source view it lands at p = K_src (R X_ref + t) with [R|t] = src_cam_from_ref_cam, i.e.
    p = (K_src R K_ref^-1) (x, y, 1) d + K_src t, sampled at p.xy / p.z with bilinear
    interpolation, zeros outside the image, pixel centres at integers (align_corners=True).
    The relative transforms are formed in float64 (aerial scenes have large world coordinates)
    and only then cast to the feature dtype.

Two implementations of the same bilinear sampling: ``F.grid_sample`` when run eagerly, and,
inside ``torch.compile``, an explicit four-tap gather (``bilinear_taps``, then ``gather_taps``)
that inductor fuses with what follows; on source maps stored channels-last with a zero border
it reads each tap's C channels as one contiguous row and tests no bounds. (At 384x288, 4 views:
32 ms a depth step eagerly with ``grid_sample``, 11 ms compiled with the taps computed in a
graph of their own.)
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

_MIN_DEPTH = 1e-6


def relative_homography(K: torch.Tensor, cam_from_world: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per source view ``(M, t)`` with ``p_src = M (x, y, 1) d + t`` for reference pixels.

    K: (B, V, 3, 3) and cam_from_world: (B, V, 4, 4), view 0 the reference.
    Returns M: (B, V-1, 3, 3) and t: (B, V-1, 3), float64.
    """
    if K.ndim != 4 or K.shape[-2:] != (3, 3) or cam_from_world.shape[:2] != K.shape[:2] \
            or cam_from_world.shape[-2:] != (4, 4):
        raise ValueError(f"expected K (B, V, 3, 3) and cam_from_world (B, V, 4, 4), "
                         f"got {tuple(K.shape)} and {tuple(cam_from_world.shape)}")
    K = K.double()
    T = cam_from_world.double()
    src_from_ref = T[:, 1:] @ torch.linalg.inv(T[:, :1])           # (B, V-1, 4, 4)
    K_ref_inv = torch.linalg.inv(K[:, :1])                            # (B, 1, 3, 3)
    M = K[:, 1:] @ src_from_ref[..., :3, :3] @ K_ref_inv
    t = (K[:, 1:] @ src_from_ref[..., :3, 3:])[..., 0]
    return M, t


class HomographyWarper:
    """Warps source features (B, N, C, H, W) to reference depths; the pixel grid is precomputed.

    ``warper(src, depth)`` with depth (B,) (one fronto-parallel plane per batch item) or
    (B, H, W) (per-pixel depth) returns (B, N, C, H, W); ``warper.warp_view(features, j, depth)``
    warps source view j's (B, C, H, W) features alone. The source maps it is given carry
    ``border`` zero pixels on every side (``MIN_GATHER_BORDER`` lets the compiled gather read
    its taps unchecked); H, W are the reference's size.
    """

    def __init__(self, K: torch.Tensor, cam_from_world: torch.Tensor, height: int, width: int,
                 dtype: torch.dtype = torch.float32, border: int = 0):
        M, t = relative_homography(K, cam_from_world)
        ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64, device=K.device),
                                torch.arange(width, dtype=torch.float64, device=K.device),
                                indexing="ij")
        pix = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)   # (3, HW)
        self.rays = (M @ pix).to(dtype)                                    # (B, N, 3, HW)
        self.offset = t.to(dtype)[..., None]                               # (B, N, 3, 1)
        self.height, self.width = height, width
        self.border = border

    @property
    def num_sources(self) -> int:
        return self.rays.shape[1]

    def _project(self, depth: torch.Tensor, view: int | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Source pixel coordinates x, y and the mask of points behind the source camera, each
        (B, n, H*W), for ``depth`` (B,) or (B, H, W); n = N, or 1 with ``view`` given."""
        B = self.rays.shape[0]
        d = depth.to(self.rays.dtype).reshape(B, 1, 1, -1)
        rays, offset = self.rays, self.offset
        if view is not None:
            rays, offset = rays[:, view:view + 1], offset[:, view:view + 1]
        p = rays * d + offset                                              # (B, n, 3, HW)
        z = p[:, :, 2]
        behind = z <= _MIN_DEPTH
        z = torch.where(behind, torch.ones_like(z), z)
        return p[:, :, 0] / z, p[:, :, 1] / z, behind

    def sample_grid(self, depth: torch.Tensor, view: int | None = None) -> torch.Tensor:
        """Normalised sampling grid (B, N, H, W, 2) for ``depth`` (B,) or (B, H, W).

        With ``view`` given, only that source view's grid, as (B, 1, H, W, 2).
        """
        x, y, behind = self._project(depth, view)
        gx = x * (2.0 / max(self.width - 1, 1)) - 1.0
        gy = y * (2.0 / max(self.height - 1, 1)) - 1.0
        outside = torch.full_like(gx, -2.0)
        gx = torch.where(behind, outside, gx)
        gy = torch.where(behind, outside, gy)
        return torch.stack([gx, gy], dim=-1).view(x.shape[0], -1, self.height, self.width, 2)

    def source_pixels(self, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Source pixel coordinates (x, y), each (B, N, H*W), of the reference pixels at ``depth``
        (B,) or (B, H, W); points behind a source camera get x = y = -2 (outside the image)."""
        x, y, behind = self._project(depth)
        outside = torch.full_like(x, -2.0)
        return torch.where(behind, outside, x), torch.where(behind, outside, y)

    def bilinear_taps(self, depth: torch.Tensor) -> BilinearTaps:
        """The four bilinear taps of every reference pixel at ``depth`` in every source view,
        for sources with a zero border of ``border`` >= 2 pixels (``gather_taps``)."""
        x, y = self.source_pixels(depth)
        return bilinear_taps(x, y, self.height, self.width, self.border)

    def __call__(self, src: torch.Tensor, depth: torch.Tensor,
                 taps: BilinearTaps | None = None) -> torch.Tensor:
        """All source views warped: src (B, N, C, Hs + 2b, Ws + 2b) with b = ``border`` zero
        pixels around each map -> (B, N, C, H, W), in src's layout (a channels-last src, i.e.
        memory (B, N, Hs, Ws, C), gives a channels-last result). Inside ``torch.compile`` with
        b >= 2, by ``gather_taps`` (with ``taps``, ``bilinear_taps(depth)`` computed before)."""
        B, N, C = src.shape[:3]
        if torch.compiler.is_compiling() and self.border >= MIN_GATHER_BORDER:
            taps = taps if taps is not None else self.bilinear_taps(depth)
            return gather_taps(src, taps).view(B, N, self.height, self.width, C).permute(0, 1, 4, 2, 3)
        src = self._interior(src)
        grid = self.sample_grid(depth).to(src.dtype)
        out = F.grid_sample(src.reshape(B * N, C, *src.shape[-2:]),
                            grid.reshape(B * N, self.height, self.width, 2),
                            mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.view(B, N, C, self.height, self.width)

    def _interior(self, maps: torch.Tensor) -> torch.Tensor:
        b = self.border
        return maps[..., b:maps.shape[-2] - b, b:maps.shape[-1] - b] if b else maps

    def warp_in_chunks(self, src: torch.Tensor, depth: torch.Tensor,
                       taps: BilinearTaps | None = None):
        """Yield the warped source views (B, n, C, H, W): one view at a time when run eagerly
        (memory of one warped view), all N at once inside ``torch.compile`` (one fused gather)."""
        if torch.compiler.is_compiling():
            yield self(src, depth, taps)
            return
        for j in range(self.num_sources):
            yield self.warp_view(src[:, j], j, depth)[:, None]

    def warp_view(self, features: torch.Tensor, view: int, depth: torch.Tensor) -> torch.Tensor:
        """Source view ``view``'s ``features`` (B, C, H, W) (plus ``border``) warped to ``depth``:
        (B, C, H, W)."""
        grid = self.sample_grid(depth, view)[:, 0].to(features.dtype)
        return F.grid_sample(self._interior(features), grid, mode="bilinear", padding_mode="zeros",
                             align_corners=True)


MIN_GATHER_BORDER = 2
"""Zero border (pixels) source maps need for ``gather_taps``: every tap then lies inside the
bordered map, so no tap is tested against the image bounds."""


class BilinearTaps(NamedTuple):
    """Where to read the four bilinear taps of P points in N maps of a bordered source table.

    ``index`` (B, N, P) int32: row of the top-left tap in the table of all pixels of all maps
    (``gather_taps``); the other taps are the next pixel, the one below and below-right.
    ``weight`` (B, N, P, 4) float: their weights, in that order.
    """

    index: torch.Tensor
    weight: torch.Tensor


def bilinear_taps(x: torch.Tensor, y: torch.Tensor, height: int, width: int, border: int
                  ) -> BilinearTaps:
    """Taps of pixel coordinates x, y (B, N, P) in height x width maps with a zero border of
    ``border`` >= 2 pixels (integer coordinates are pixel centres).

    Coordinates are clamped to [-1, size] first, which changes no sample: beyond that every tap
    is outside the image anyway, and at exactly -1 the tap at 0 weighs 0. The taps then lie in
    the border, where the zeros give ``grid_sample``'s ``padding_mode="zeros"``.
    """
    if border < MIN_GATHER_BORDER:
        raise ValueError(f"bilinear_taps needs a zero border of >= {MIN_GATHER_BORDER} pixels, "
                         f"got {border}")
    B, N = x.shape[:2]
    x = torch.nan_to_num(x, nan=-1.0).clamp(-1.0, width)
    y = torch.nan_to_num(y, nan=-1.0).clamp(-1.0, height)
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    row_length = width + 2 * border
    first = torch.arange(B * N, device=x.device, dtype=torch.int32).view(B, N, 1) \
        * ((height + 2 * border) * row_length)
    index = first + (y0.int() + border) * row_length + (x0.int() + border)
    gx, gy = 1.0 - fx, 1.0 - fy
    return BilinearTaps(index, torch.stack([gx * gy, fx * gy, gx * fy, fx * fy], dim=-1))


def gather_taps(src: torch.Tensor, taps: BilinearTaps) -> torch.Tensor:
    """Bilinear samples (B, N, P, C) of bordered source maps src (B, N, C, H + 2b, W + 2b) at
    ``taps`` (``bilinear_taps``). Differentiable in src and in the tap weights.

    Meant for ``torch.compile``, on channels-last maps: each tap is one contiguous row of C
    values (eagerly ``grid_sample`` is faster).
    """
    B, N, C, Hb, Wb = src.shape
    table = src.permute(0, 1, 3, 4, 2).reshape(B * N * Hb * Wb, C)          # one row per pixel
    weight = taps.weight.to(src.dtype)
    out = None
    for k, offset in enumerate((0, 1, Wb, Wb + 1)):
        tap = table[taps.index + offset] * weight[..., k:k + 1]
        out = tap if out is None else out + tap
    return out
