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
inside ``torch.compile``, an explicit four-tap gather (``gather_bilinear``) that inductor fuses
with what follows; on features stored channels-last it reads each tap's C channels as one
contiguous row (3.6x faster than eager ``grid_sample`` at 384x288, 4 views, ``bench/speed.py``).
"""

from __future__ import annotations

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
    warps source view j's (B, C, H, W) features alone.
    """

    def __init__(self, K: torch.Tensor, cam_from_world: torch.Tensor, height: int, width: int,
                 dtype: torch.dtype = torch.float32):
        M, t = relative_homography(K, cam_from_world)
        ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64, device=K.device),
                                torch.arange(width, dtype=torch.float64, device=K.device),
                                indexing="ij")
        pix = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(3, -1)   # (3, HW)
        self.rays = (M @ pix).to(dtype)                                    # (B, N, 3, HW)
        self.offset = t.to(dtype)[..., None]                               # (B, N, 3, 1)
        self.height, self.width = height, width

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

    def __call__(self, src: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """All source views warped: src (B, N, C, Hs, Ws) -> (B, N, C, H, W), in src's layout
        (a channels-last src, i.e. memory (B, N, Hs, Ws, C), gives a channels-last result)."""
        B, N, C, Hs, Ws = src.shape
        if torch.compiler.is_compiling():
            x, y = self.source_pixels(depth)
            return gather_bilinear(src, x, y).view(B, N, self.height, self.width, C
                                                   ).permute(0, 1, 4, 2, 3)
        grid = self.sample_grid(depth).to(src.dtype)
        out = F.grid_sample(src.reshape(B * N, C, Hs, Ws), grid.reshape(B * N, self.height, self.width, 2),
                            mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.view(B, N, C, self.height, self.width)

    def warp_in_chunks(self, src: torch.Tensor, depth: torch.Tensor):
        """Yield the warped source views (B, n, C, H, W): one view at a time when run eagerly
        (memory of one warped view), all N at once inside ``torch.compile`` (one fused gather)."""
        if torch.compiler.is_compiling():
            yield self(src, depth)
            return
        for j in range(self.num_sources):
            yield self.warp_view(src[:, j], j, depth)[:, None]

    def warp_view(self, features: torch.Tensor, view: int, depth: torch.Tensor) -> torch.Tensor:
        """Source view ``view``'s ``features`` (B, C, H, W) warped to ``depth``: (B, C, H, W)."""
        grid = self.sample_grid(depth, view)[:, 0].to(features.dtype)
        return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros",
                             align_corners=True)


def gather_bilinear(src: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of src (B, N, C, Hs, Ws) at pixel coordinates x, y (B, N, P): (B, N, P, C).

    Integer coordinates are pixel centres; taps outside the image count as zero (as
    ``grid_sample`` with ``padding_mode="zeros"``, ``align_corners=True``). Differentiable in
    src and in x, y. Meant for ``torch.compile``: eagerly it is slower than ``grid_sample``.
    """
    B, N, C, Hs, Ws = src.shape
    # clamping changes no result: beyond one pixel outside, every tap is outside anyway
    x = x.clamp(-2.0, Ws + 1.0)
    y = y.clamp(-2.0, Hs + 1.0)
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    xi, yi = x0.long(), y0.long()
    rows = src.permute(0, 1, 3, 4, 2)                                      # (B, N, Hs, Ws, C)
    b = torch.arange(B, device=src.device).view(B, 1, 1)
    n = torch.arange(N, device=src.device).view(1, N, 1)
    out = None
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            xt, yt = xi + dx, yi + dy
            inside = (xt >= 0) & (xt < Ws) & (yt >= 0) & (yt < Hs)
            weight = torch.where(inside, wx * wy, torch.zeros_like(wx)).to(src.dtype)
            tap = rows[b, n, yt.clamp(0, Hs - 1), xt.clamp(0, Ws - 1)] * weight[..., None]
            out = tap if out is None else out + tap
    return out
