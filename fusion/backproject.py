"""Back-projection of filtered depth maps into coloured world points with confidences.

Convention:
    ``cam_from_world`` (4, 4) world-to-camera, OpenCV axes; ``K`` (3, 3) with integer pixel
    centres: pixel (x, y) at depth d is the camera point ``d * K^-1 (x, y, 1)``. Pixel indices
    are row-major, ``y * W + x``. World points are float64 whatever the depth's dtype: aerial
    world coordinates (UTM, ~1e6 m) lose centimetres in float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fusion.consistency import FilterResult
from fusion.normals import normals_from_depth


@dataclass(frozen=True)
class ViewPoints:
    """Points of one or more views, all rows aligned (P points).

    Fields: ``points`` (P, 3) float64 world; ``colors`` (P, 3) uint8 or None; ``normals``
    (P, 3) float32 world unit normals or None; ``c_geo`` (P,) float32; ``num_consistent`` (P,)
    int32; ``pixel_index`` (P,) int64 row-major pixel in its view; ``view_index`` (P,) int32.
    """

    points: torch.Tensor
    colors: torch.Tensor | None
    normals: torch.Tensor | None
    c_geo: torch.Tensor
    num_consistent: torch.Tensor
    pixel_index: torch.Tensor
    view_index: torch.Tensor

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _camera(array, name: str, shape: tuple[int, int], device) -> torch.Tensor:
    """A float64 camera tensor on ``device`` from numpy or torch, shape-checked."""
    out = torch.as_tensor(np.asarray(array.detach().cpu() if isinstance(array, torch.Tensor)
                                     else array, dtype=np.float64), device=device)
    if tuple(out.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(out.shape)}")
    return out


def backproject(depth: torch.Tensor, mask: torch.Tensor | None, K, cam_from_world,
                colors: torch.Tensor | None = None):
    """World points of the pixels in ``mask`` (all pixels with depth when None).

    Shapes: ``depth`` (H, W), ``mask`` (H, W) bool, ``K`` (3, 3), ``cam_from_world`` (4, 4),
    ``colors`` (H, W, 3) uint8 or None. Returns ``(points (P, 3) float64, colors (P, 3) uint8
    or None, pixel_index (P,) int64)``; pixels without depth are skipped even when in ``mask``.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {tuple(depth.shape)}")
    height, width = depth.shape
    keep = torch.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask must match depth's shape {(height, width)}, "
                             f"got {tuple(mask.shape)}")
        keep &= mask.to(torch.bool)
    if colors is not None and tuple(colors.shape) != (height, width, 3):
        raise ValueError(f"colors must be ({height}, {width}, 3), got {tuple(colors.shape)}")
    pixel_index = torch.nonzero(keep.reshape(-1), as_tuple=False)[:, 0]
    K64 = _camera(K, "K", (3, 3), depth.device)
    T64 = _camera(cam_from_world, "cam_from_world", (4, 4), depth.device)
    xs = (pixel_index % width).to(torch.float64)
    ys = (pixel_index // width).to(torch.float64)
    d = depth.reshape(-1)[pixel_index].to(torch.float64)
    rays = torch.linalg.solve(K64, torch.stack([xs, ys, torch.ones_like(xs)]))   # (3, P)
    cam_points = rays * d
    R, t = T64[:3, :3], T64[:3, 3:4]
    world = (R.T @ (cam_points - t)).T.contiguous()
    point_colors = None if colors is None else colors.reshape(-1, 3)[pixel_index]
    return world, point_colors, pixel_index


def view_points(result: FilterResult, K, cam_from_world, colors: torch.Tensor | None = None,
                with_normals: bool = False, view_index: int = 0) -> ViewPoints:
    """Points of one filtered view with its confidences (``result.fused_depth`` where kept).

    ``colors`` (H, W, 3) uint8 at the depth map's resolution or None. Normals, when asked, come
    from the fused depth map (``fusion.normals.normals_from_depth``) rotated into the world.
    """
    points, point_colors, pixel_index = backproject(result.fused_depth, result.mask, K,
                                                    cam_from_world, colors)
    normals = None
    if with_normals:
        cam_normals = normals_from_depth(result.fused_depth, K).reshape(-1, 3)[pixel_index]
        R = _camera(cam_from_world, "cam_from_world", (4, 4), points.device)[:3, :3]
        normals = (cam_normals.to(torch.float64) @ R).to(torch.float32)   # R^T n per row
    return ViewPoints(points=points, colors=point_colors, normals=normals,
                      c_geo=result.c_geo.reshape(-1)[pixel_index].to(torch.float32),
                      num_consistent=result.num_consistent.reshape(-1)[pixel_index],
                      pixel_index=pixel_index,
                      view_index=torch.full_like(pixel_index, view_index, dtype=torch.int32))


def concat_view_points(parts: Sequence[ViewPoints]) -> ViewPoints:
    """Concatenate points of several views (all with or all without colours / normals)."""
    if not parts:
        raise ValueError("concat_view_points: nothing to concatenate")

    def cat(name: str):
        values = [getattr(p, name) for p in parts]
        if all(v is None for v in values):
            return None
        if any(v is None for v in values):
            raise ValueError(f"concat_view_points: '{name}' is missing in some parts only")
        return torch.cat(values)

    return ViewPoints(points=cat("points"), colors=cat("colors"), normals=cat("normals"),
                      c_geo=cat("c_geo"), num_consistent=cat("num_consistent"),
                      pixel_index=cat("pixel_index"), view_index=cat("view_index"))
