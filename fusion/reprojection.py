"""Forward-backward reprojection of a reference depth map against its neighbours.

For every reference pixel p with depth D(p): lift to 3D, project into neighbour j at q, read the
neighbour's depth at q (bilinear), lift that to 3D and project it back into the reference at p'
with depth d'. The reprojection error is ``xi_p = ||p - p'||`` (pixels) and the relative depth
error ``xi_d = |D(p) - d'| / D(p)`` (paper, section 5). All neighbours are handled in one batch.

Convention:
    ``cam_from_world`` is (4, 4) world-to-camera with OpenCV axes (x right, y down, z forward);
    ``K`` is (3, 3) with integer pixel centres: pixel (x, y) is the ray ``K^-1 (x, y, 1)``, the
    upper-left pixel's centre is (0, 0). Depth is the camera z. A depth that is not finite or
    not > 0 marks a pixel without depth. Neighbour maps share one size (Hs, Ws) that may differ
    from the reference's (H, W); use ``stack_depth_maps`` to pad maps of mixed sizes (padding
    reads as "no depth", so the result is the same as with per-neighbour sizes).

Sampling: the neighbour depth at q is bilinear over the four surrounding pixels, restricted to
those on the surface the point hits: the pixel closest in depth to the point's own depth in that
neighbour anchors it, and pixels more than ``surface_rel_depth`` (1 %, the loosest depth
tolerance of the checks) away from the anchor are left out and the weights renormalised. Plain
bilinear mixing would blend the two sides of every depth edge, and one outlier pixel would spoil
the four samples around it (a third of all samples with 10 % outliers). q is invalid outside
the map's pixel centres ([0, Ws - 1] x [0, Hs - 1]) and where the neighbour has no depth: none
of the four pixels with a bilinear weight of at least ``MIN_TAP_WEIGHT`` (1e-3, to ignore
rounding) has a depth.

Precision and memory: the camera chains are composed in float64 and cast to the depth's dtype
(float32 results follow float64 ones to 1e-4 in C_geo, tested). Peak memory of
``filter_depth`` is about 36 float arrays of N x H x W (measured on the CPU: 0.67 GB for 10
neighbours at 800 x 600 in float32).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

# Pixels with less bilinear weight than this take no part in a sample, so a point a rounding
# error away from a pixel next to a hole does not read that pixel.
MIN_TAP_WEIGHT = 1e-3


@dataclass(frozen=True)
class Reprojection:
    """Per neighbour and reference pixel, all (N, H, W) in the depth's dtype unless noted.

    Fields:
        reproj_error_px: ``xi_p``, distance between p and the back-projected p' in pixels.
        rel_depth_error: ``xi_d = |D(p) - d'| / D(p)``.
        reprojected_depth: d', the neighbour's depth at q seen from the reference camera.
        valid: bool, True where p has depth, q lies in front of and inside neighbour j with a
            depth there, and p' lies in front of the reference. Errors are +inf elsewhere.
    """

    reproj_error_px: torch.Tensor
    rel_depth_error: torch.Tensor
    reprojected_depth: torch.Tensor
    valid: torch.Tensor


def has_depth(depth: torch.Tensor) -> torch.Tensor:
    """Bool mask of pixels holding a usable depth (finite and > 0)."""
    return torch.isfinite(depth) & (depth > 0)


def stack_depth_maps(depths: Sequence[torch.Tensor]) -> torch.Tensor:
    """Stack (Hj, Wj) maps into (N, max H, max W), padding right and bottom with 0 (= no depth)."""
    if len(depths) == 0:
        raise ValueError("stack_depth_maps: need at least one depth map")
    height = max(int(d.shape[0]) for d in depths)
    width = max(int(d.shape[1]) for d in depths)
    out = depths[0].new_zeros((len(depths), height, width))
    for j, d in enumerate(depths):
        out[j, : d.shape[0], : d.shape[1]] = d
    return out


def pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(3, H * W) homogeneous pixel centres (x, y, 1), row-major, dtype/device of ``like``."""
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones_like(xs).reshape(-1)])


def _as_float64(array, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A camera array as float64 numpy (from torch or numpy), shape-checked."""
    out = array.detach().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)
    out = out.astype(np.float64, copy=False)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    return out


def _pixel_transforms(K_dst: np.ndarray, dst_from_src: np.ndarray, K_src: np.ndarray):
    """(M, m) with ``dst_pixel_h = depth_src * M @ (x, y, 1) + m`` for src pixels at that depth.

    Shapes: K_dst (..., 3, 3), dst_from_src (..., 4, 4), K_src (..., 3, 3) -> M (..., 3, 3),
    m (..., 3).
    """
    M = K_dst @ dst_from_src[..., :3, :3] @ np.linalg.inv(K_src)
    m = (K_dst @ dst_from_src[..., :3, 3:4])[..., 0]
    return M, m


def _sample_surface(depths: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                    expected: torch.Tensor, surface_rel_depth: float):
    """Surface-aware bilinear depth of (N, Hs, Ws) maps at points (x, y), each (N, P).

    ``expected`` (N, P) is the depth the point being checked has in each map's camera. Of the
    four pixels around a point, those with a weight (>= ``MIN_TAP_WEIGHT``) and a depth are the
    candidates; the one closest in depth to ``expected`` anchors the surface, and the bilinear
    weights are renormalised over the candidates within ``surface_rel_depth`` of the anchor. On
    a smooth surface that is plain bilinear interpolation; at a depth edge or next to an outlier
    pixel it keeps only the surface the anchor lies on. Returns (values (N, P), valid (N, P)).
    """
    num, height, width = depths.shape
    flat = depths.reshape(num, height * width)
    slack = MIN_TAP_WEIGHT
    on_map = (x >= -slack) & (x <= width - 1 + slack) & (y >= -slack) & (y <= height - 1 + slack)
    x = x.clamp(-1.0, float(width - 1))
    y = y.clamp(-1.0, float(height - 1))
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    column_ok = (on_map & (x0 >= 0), on_map & (x0 + 1 <= width - 1))
    row_ok = (y0 >= 0, y0 + 1 <= height - 1)
    base = (y0 * width + x0).long()
    del x, y, x0, y0, on_map
    taps = ((0, 0), (1, 0), (0, 1), (1, 1))

    def weight_of(dx: int, dy: int) -> torch.Tensor:
        return (fx if dx else 1 - fx) * (fy if dy else 1 - fy)

    # Pass 1: each tap's depth (0 where it is outside, has no depth or no weight) and the
    # anchor, tracked on the way (reductions over a stacked tap axis are slow on the CPU).
    zero = torch.zeros_like(fx)
    values, anchor, best_gap = [], zero, torch.full_like(fx, float("inf"))
    for dx, dy in taps:
        index = (base + (dy * width + dx)).clamp_(0, height * width - 1)
        value = torch.gather(flat, 1, index)
        ok = (column_ok[dx] & row_ok[dy] & has_depth(value)
              & (weight_of(dx, dy) >= MIN_TAP_WEIGHT))
        value = torch.where(ok, value, zero)
        gap = torch.where(ok, (value - expected).abs(), best_gap)
        closer = gap < best_gap
        anchor = torch.where(closer, value, anchor)
        best_gap = torch.where(closer, gap, best_gap)
        values.append(value)
    del base, best_gap
    # Pass 2: bilinear weights renormalised over the taps on the anchor's surface.
    limit = surface_rel_depth * anchor
    numerator, denominator = zero, zero
    for (dx, dy), value in zip(taps, values):
        keep = (value > 0) & ((value - anchor).abs() <= limit)
        weight = torch.where(keep, weight_of(dx, dy), zero)
        numerator = numerator + weight * value
        denominator = denominator + weight
    valid = denominator > 0
    return numerator / torch.where(valid, denominator, torch.ones_like(denominator)), valid


def _affine_row(M: torch.Tensor, row: int, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Row ``row`` of ``M @ (u, v, 1)``: (N, 3, 3) ``M``, (N or 1, P) ``u``, ``v`` -> (N, P)."""
    return M[:, row, 0:1] * u + M[:, row, 1:2] * v + M[:, row, 2:3]


def reproject(ref_depth: torch.Tensor, ref_K, ref_cam_from_world, src_depths: torch.Tensor,
              src_K, src_cam_from_world, surface_rel_depth: float = 0.01) -> Reprojection:
    """Reproject ``ref_depth`` (H, W) through each of ``src_depths`` (N, Hs, Ws) and back.

    ``ref_K`` (3, 3), ``ref_cam_from_world`` (4, 4), ``src_K`` (N, 3, 3), ``src_cam_from_world``
    (N, 4, 4): torch tensors or numpy arrays. ``surface_rel_depth``: neighbour pixels whose
    depths differ by more than this (relative) are not mixed when sampling (see module doc).
    Returns a ``Reprojection`` of (N, H, W) tensors on the depth's device and dtype.
    """
    if ref_depth.ndim != 2:
        raise ValueError(f"ref_depth must be (H, W), got shape {tuple(ref_depth.shape)}")
    if src_depths.ndim != 3:
        raise ValueError(f"src_depths must be (N, Hs, Ws), got shape {tuple(src_depths.shape)}")
    if src_depths.dtype != ref_depth.dtype or src_depths.device != ref_depth.device:
        raise ValueError("src_depths must share ref_depth's dtype and device, got "
                         f"{src_depths.dtype}/{src_depths.device} vs "
                         f"{ref_depth.dtype}/{ref_depth.device}")
    num = src_depths.shape[0]
    height, width = ref_depth.shape
    K_ref = _as_float64(ref_K, "ref_K", (3, 3))
    T_ref = _as_float64(ref_cam_from_world, "ref_cam_from_world", (4, 4))
    K_src = _as_float64(src_K, "src_K", (num, 3, 3))
    T_src = _as_float64(src_cam_from_world, "src_cam_from_world", (num, 4, 4))
    src_from_ref = T_src @ np.linalg.inv(T_ref)
    ref_from_src = np.linalg.inv(src_from_ref)

    def to_tensor(array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array, dtype=ref_depth.dtype, device=ref_depth.device)

    M_fwd, m_fwd = map(to_tensor, _pixel_transforms(K_src, src_from_ref, K_ref[None]))
    M_bwd, m_bwd = map(to_tensor, _pixel_transforms(K_ref[None], ref_from_src, K_src))

    pixels = pixel_grid(height, width, ref_depth)
    xs, ys = pixels[0:1], pixels[1:2]                                  # (1, P) each
    depth = ref_depth.reshape(1, -1)
    ref_ok = has_depth(depth)
    depth = torch.where(ref_ok, depth, torch.ones_like(depth))
    one = torch.ones((), dtype=depth.dtype, device=depth.device)

    # Reference pixel at its depth -> neighbour pixel (qx, qy) at depth qz, all (N, P).
    qz = depth * _affine_row(M_fwd, 2, xs, ys) + m_fwd[:, 2:3]
    in_front = qz > 0
    inv = 1 / torch.where(in_front, qz, one)
    outside = torch.full_like(qz, -2.0)
    qx = torch.where(in_front, (depth * _affine_row(M_fwd, 0, xs, ys) + m_fwd[:, 0:1]) * inv,
                     outside)
    qy = torch.where(in_front, (depth * _affine_row(M_fwd, 1, xs, ys) + m_fwd[:, 1:2]) * inv,
                     outside)
    del inv, outside
    src_depth, sampled = _sample_surface(src_depths, qx, qy, qz, surface_rel_depth)
    del qz
    # Neighbour pixel at its sampled depth -> back into the reference at (px, py), depth pz.
    src_depth = torch.where(sampled, src_depth, one)
    pz = src_depth * _affine_row(M_bwd, 2, qx, qy) + m_bwd[:, 2:3]
    back_in_front = pz > 0
    inv = 1 / torch.where(back_in_front, pz, one)
    px = (src_depth * _affine_row(M_bwd, 0, qx, qy) + m_bwd[:, 0:1]) * inv
    py = (src_depth * _affine_row(M_bwd, 1, qx, qy) + m_bwd[:, 1:2]) * inv
    del inv, qx, qy, src_depth
    valid = ref_ok & in_front & sampled & back_in_front
    inf = torch.full_like(pz, float("inf"))
    reproj_error = torch.where(valid, torch.hypot(px - xs, py - ys), inf)
    del px, py
    rel_depth_error = torch.where(valid, (pz - depth).abs() / depth, inf)
    reprojected_depth = torch.where(valid, pz, torch.zeros_like(pz))
    shape = (num, height, width)
    return Reprojection(reproj_error_px=reproj_error.reshape(shape),
                        rel_depth_error=rel_depth_error.reshape(shape),
                        reprojected_depth=reprojected_depth.reshape(shape),
                        valid=valid.reshape(shape))
