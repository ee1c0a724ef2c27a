"""Differentiable homography warping of source feature maps onto reference depth planes.

Convention:
    Cameras are given as K (3x3, integer pixel centres) and cam_from_world (4x4, OpenCV axes).
    A reference pixel (x, y) at depth d (reference camera z) lies at X_ref = d K_ref^-1 (x, y, 1).
    In a source view it lands at p = K_src (R X_ref + t) with [R|t] = src_cam_from_ref_cam, i.e.
    p = (K_src R K_ref^-1) (x, y, 1) d + K_src t, sampled at p.xy / p.z with bilinear
    interpolation, zeros outside the image, pixel centres at integers (align_corners=True).
    The relative transforms are formed in float64 (aerial scenes have large world coordinates)
    and only then cast to the feature dtype.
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

    def sample_grid(self, depth: torch.Tensor, view: int | None = None) -> torch.Tensor:
        """Normalised sampling grid (B, N, H, W, 2) for ``depth`` (B,) or (B, H, W).

        With ``view`` given, only that source view's grid, as (B, 1, H, W, 2).
        """
        B = self.rays.shape[0]
        if depth.ndim == 1:
            d = depth.to(self.rays.dtype).view(B, 1, 1, 1)
        else:
            d = depth.to(self.rays.dtype).reshape(B, 1, 1, -1)
        rays, offset = self.rays, self.offset
        if view is not None:
            rays, offset = rays[:, view:view + 1], offset[:, view:view + 1]
        p = rays * d + offset                                              # (B, N, 3, HW)
        z = p[:, :, 2]
        behind = z <= _MIN_DEPTH
        z = torch.where(behind, torch.ones_like(z), z)
        gx = p[:, :, 0] / z * (2.0 / max(self.width - 1, 1)) - 1.0
        gy = p[:, :, 1] / z * (2.0 / max(self.height - 1, 1)) - 1.0
        outside = torch.full_like(gx, -2.0)
        gx = torch.where(behind, outside, gx)
        gy = torch.where(behind, outside, gy)
        return torch.stack([gx, gy], dim=-1).view(B, -1, self.height, self.width, 2)

    def __call__(self, src: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        B, N, C, Hs, Ws = src.shape
        grid = self.sample_grid(depth).to(src.dtype)
        out = F.grid_sample(src.reshape(B * N, C, Hs, Ws), grid.reshape(B * N, self.height, self.width, 2),
                            mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.view(B, N, C, self.height, self.width)

    def warp_view(self, features: torch.Tensor, view: int, depth: torch.Tensor) -> torch.Tensor:
        """Source view ``view``'s ``features`` (B, C, H, W) warped to ``depth``: (B, C, H, W)."""
        grid = self.sample_grid(depth, view)[:, 0].to(features.dtype)
        return F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros",
                             align_corners=True)
