"""Surface normals from a depth map.

Convention:
    ``K`` (3, 3) with integer pixel centres; pixel (x, y) at depth d is the camera point
    ``d * K^-1 (x, y, 1)`` (OpenCV axes: x right, y down, z forward). Normals are in the camera
    frame, unit length, and face the camera (``n . X < 0``), as COLMAP's normal maps do.

Tangents are one-sided differences of neighbouring camera points along x and y; of the two
sides the one whose depth is closer to the pixel's is used, so normals stay exact up to a depth
edge instead of bending across it. ``stride_px`` > 1 takes differences that many pixels apart,
which averages out per-pixel depth noise. Pixels without depth, or without a neighbour with
depth along x or y, get a zero normal.
"""

from __future__ import annotations

import numpy as np
import torch

from fusion.reprojection import has_depth, pixel_grid


def _shift(values: torch.Tensor, offset: int, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``values`` moved so out[i] = values[i + offset] along ``dim`` of (H, W, ...) and a mask of
    positions where i + offset is inside the map."""
    size = values.shape[dim]
    index = torch.arange(size, device=values.device) + offset
    inside = (index >= 0) & (index < size)
    out = values.index_select(dim, index.clamp(0, size - 1))
    shape = [1] * 2
    shape[dim] = size
    return out, inside.reshape(shape)


def _tangent(points: torch.Tensor, depth: torch.Tensor, ok: torch.Tensor, stride: int, dim: int):
    """(H, W, 3) difference of camera points along ``dim`` and (H, W) validity."""
    fwd_pts, fwd_in = _shift(points, stride, dim)
    bwd_pts, bwd_in = _shift(points, -stride, dim)
    fwd_d, _ = _shift(depth, stride, dim)
    bwd_d, _ = _shift(depth, -stride, dim)
    fwd_ok = ok & fwd_in & _shift(ok, stride, dim)[0]
    bwd_ok = ok & bwd_in & _shift(ok, -stride, dim)[0]
    use_fwd = fwd_ok & (~bwd_ok | ((fwd_d - depth).abs() <= (bwd_d - depth).abs()))
    tangent = torch.where(use_fwd[..., None], fwd_pts - points, points - bwd_pts)
    return tangent, fwd_ok | bwd_ok


def normals_from_depth(depth: torch.Tensor, K, stride_px: int = 1) -> torch.Tensor:
    """(H, W, 3) camera-frame unit normals of ``depth`` (H, W) in its dtype, 0 where undefined."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {tuple(depth.shape)}")
    if stride_px < 1:
        raise ValueError(f"stride_px must be >= 1, got {stride_px}")
    height, width = depth.shape
    K_inv = np.linalg.inv(np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K,
                                     dtype=np.float64))
    rays = torch.as_tensor(K_inv, dtype=depth.dtype, device=depth.device) @ pixel_grid(
        height, width, depth)
    ok = has_depth(depth)
    safe_depth = torch.where(ok, depth, torch.zeros_like(depth))
    points = (rays * safe_depth.reshape(1, -1)).T.reshape(height, width, 3)
    tangent_x, ok_x = _tangent(points, safe_depth, ok, stride_px, dim=1)
    tangent_y, ok_y = _tangent(points, safe_depth, ok, stride_px, dim=0)
    normal = torch.linalg.cross(tangent_x, tangent_y, dim=-1)
    facing = (normal * points).sum(dim=-1, keepdim=True)
    normal = torch.where(facing > 0, -normal, normal)
    length = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    defined = (ok & ok_x & ok_y)[..., None] & (length > 0)
    return torch.where(defined, normal / torch.where(defined, length, torch.ones_like(length)),
                       torch.zeros_like(normal))
