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
from fusion.reprojection import as_float64, has_depth, pixel_coordinates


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
    keep = has_depth(depth)
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask must match depth's shape {(height, width)}, "
                             f"got {tuple(mask.shape)}")
        keep &= mask.to(torch.bool)
    if colors is not None and tuple(colors.shape) != (height, width, 3):
        raise ValueError(f"colors must be ({height}, {width}, 3), got {tuple(colors.shape)}")
    pixel_index = torch.nonzero(keep.reshape(-1))[:, 0]
    K64 = as_float64(K, "K", (3, 3))
    T64 = as_float64(cam_from_world, "cam_from_world", (4, 4))
    # world = d * (R^T K^-1) (x, y, 1) + centre, one coordinate at a time (a 3-wide matrix
    # product is 3x slower on the CPU).
    world_from_pixel = T64[:3, :3].T @ np.linalg.inv(K64)
    centre = -T64[:3, :3].T @ T64[:3, 3]
    d = depth.reshape(-1).index_select(0, pixel_index).to(torch.float64)
    xs, ys = pixel_coordinates(height, width, torch.float64, depth.device)
    dx, dy = xs.index_select(0, pixel_index).mul_(d), ys.index_select(0, pixel_index).mul_(d)
    world = torch.stack([(dx * a).add_(dy, alpha=b).add_(d, alpha=c).add_(o)
                         for (a, b, c), o in zip(world_from_pixel.tolist(), centre.tolist())],
                        dim=1)
    point_colors = (None if colors is None
                    else colors.reshape(-1, 3).index_select(0, pixel_index))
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
        R = torch.as_tensor(as_float64(cam_from_world, "cam_from_world", (4, 4))[:3, :3],
                            device=points.device)
        normals = (cam_normals.to(torch.float64) @ R).to(torch.float32)   # R^T n per row
    return ViewPoints(points=points, colors=point_colors, normals=normals,
                      c_geo=result.c_geo.reshape(-1).index_select(0, pixel_index).float(),
                      num_consistent=result.num_consistent.reshape(-1).index_select(
                          0, pixel_index),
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
