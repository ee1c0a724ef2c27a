"""Forward-backward reprojection of a reference depth map against its neighbours.

For a reference pixel p = (x, y) with depth D(p): lift to 3D, project into neighbour j at q,
read the neighbour's depth s at q, lift (q, s) to 3D and project it back into the reference at
p' with depth d'. The reprojection error is ``xi_p = ||p - p'||`` (pixels) and the relative
depth error ``xi_d = |D(p) - d'| / D(p)`` (paper, section 5).

Convention:
    ``cam_from_world`` is (4, 4) world-to-camera with OpenCV axes (x right, y down, z forward);
    ``K`` is (3, 3) with integer pixel centres: pixel (x, y) is the ray ``K^-1 (x, y, 1)``, the
    upper-left pixel's centre is (0, 0). Depth is the camera z. A depth that is not finite or
    not > 0 marks a pixel without depth. Neighbour maps share one size (Hs, Ws) that may differ
    from the reference's (H, W); use ``stack_depth_maps`` to pad maps of mixed sizes (padding
    reads as "no depth", so the result is the same as with per-neighbour sizes).

Closed form: with X = D (x, y, 1), the neighbour's homogeneous pixel is ``q_h = A X + b``; the
way back is the inverse affine map, whose offset is ``e = K t`` (t: the neighbour's centre in
the reference camera frame), so ``p'_h = e + k (X - e)`` with ``k = s / q_z`` (the neighbour's
depth over the depth the point has in that neighbour). Hence

    d'   = D + (1 - k) (e_z - D),
    xi_p = |1 - k| ||(e_x - x e_z, e_y - y e_z)|| / d',
    xi_d = |1 - k| |e_z - D| / D,

one projection, one sample and a few multiply-adds per (pixel, neighbour). The camera chains
(A, b, e) are composed in float64 and cast to the depth's dtype once per call; the per-pixel
work runs in the depth's dtype (float32 follows float64 to 1e-4 in C_geo, tested) on a
compacted 1-D set of pixels (``Pixels``). On the CPU it goes in blocks of about
``CPU_BLOCK_PAIRS`` (pixel, neighbour) pairs (``Pixels.chunks`` x ``Neighbours.blocks``: a
chunk of pixels against one or a few neighbours), so that a block's arrays stay in cache; on a
GPU all pairs go at once, as each operation costs a kernel launch.

Sampling the neighbour's depth at q (``sampling``):
    ``bilinear``: bilinear over the four pixels around q, restricted to those on the surface
        the point hits: pixels whose depth is ``surface_rel_depth`` (1 %, the loosest depth
        tolerance of the checks) or more away from the point's own depth in that neighbour
        (q_z) are left out and the weights renormalised. Plain bilinear mixing would blend the
        two sides of every depth edge, and one outlier pixel would spoil the four samples
        around it. q must lie within the pixel centres ([0, Ws - 1] x [0, Hs - 1], give or take
        ``MIN_TAP_WEIGHT``) and the pixels left in must hold at least ``MIN_TAP_WEIGHT`` (1e-3)
        of the bilinear weight.
    ``nearest``: the depth of the pixel whose centre is nearest q (q in
        [-0.5, Ws - 0.5] x [-0.5, Hs - 0.5]). About half the work, but its sampling error on
        slanted surfaces (up to half a pixel of slope) costs recall.
``in_frame`` (asked for by the tau scaling of the dynamic check) is that region: where the
sampler can read the map, in front of the camera, whatever the depth there.

Invalid pairs (q behind the neighbour or off its map, no depth there, p' behind the reference)
come out of the same arithmetic, without a branch per element: missing depth reads as a
sentinel of 1e12 (so |1 - k| > 1e7) and depths are clamped to at least 1e-9, which leaves such
pairs with errors far beyond any tolerance (xi_d ~ |1 - k|, or xi_p ~ |1 - k| where the depth
error is unobservable; only a neighbour whose centre nearly coincides with the point escapes
this), so c_ij = 0. Masks inside are 0.0 / 1.0 floats: on the CPU a comparison costs about 5
float operations and ``torch.where`` about 25. ``valid`` is computed explicitly only when asked
for (the grid function ``reproject`` does).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

Sampling = Literal["nearest", "bilinear"]

# Bilinear samples whose usable pixels weigh less than this are invalid (rounding guard).
MIN_TAP_WEIGHT = 1e-3
# Sentinel depths read where a neighbour has no depth / off its map (padding).
NO_DEPTH = 1e12
OFF_MAP = 2e12
# Depths (q_z, d') are clamped to at least this, so points behind a camera give huge errors.
MIN_DEPTH = 1e-9
# On the CPU, (neighbours x pixels) blocks hold about this many pairs, so that the dozen
# arrays of a block stay in the core's cache.
CPU_BLOCK_PAIRS = 1 << 15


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


@dataclass(frozen=True)
class Pixels:
    """P reference pixels in row-major order: ``index`` (P,) int64 row-major; ``x``, ``y``,
    ``depth``, ``inv_depth`` (P,) and ``points`` (4, P) = (D x, D y, D, 1), in the depth's dtype."""

    index: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    depth: torch.Tensor
    inv_depth: torch.Tensor
    points: torch.Tensor

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @staticmethod
    def of(depth: torch.Tensor, mask: torch.Tensor) -> "Pixels":
        """The pixels of (H, W) bool ``mask`` (only pixels with depth) of (H, W) ``depth``."""
        index = torch.nonzero(mask.reshape(-1))[:, 0]
        xs, ys = pixel_coordinates(*depth.shape, depth.dtype, depth.device)
        x, y = xs.index_select(0, index), ys.index_select(0, index)
        d = depth.reshape(-1).index_select(0, index)
        return Pixels(index=index, x=x, y=y, depth=d, inv_depth=1 / d,
                      points=torch.stack([d * x, d * y, d, torch.ones_like(d)]))

    def chunks(self) -> Iterator[tuple[slice, "Pixels"]]:
        """(slice, pixels) pieces of at most ``CPU_BLOCK_PAIRS`` pixels on the CPU (views);
        everything at once elsewhere."""
        size = CPU_BLOCK_PAIRS if self.index.device.type == "cpu" else max(len(self), 1)
        for start in range(0, max(len(self), 1), size):
            part = slice(start, start + size)
            yield part, Pixels(index=self.index[part], x=self.x[part], y=self.y[part],
                               depth=self.depth[part], inv_depth=self.inv_depth[part],
                               points=self.points[:, part])


@functools.lru_cache(maxsize=4)
def pixel_coordinates(height: int, width: int, dtype: torch.dtype, device: torch.device):
    """(H * W,) x and y of every pixel, row-major (cached: the pipeline's views share a size)."""
    grid = pixel_grid(height, width, torch.empty((), dtype=dtype, device=device))
    return grid[0], grid[1]


@dataclass(frozen=True)
class PairErrors:
    """A ``Pixels`` set through a block of G neighbours, each (G, P) in the depth's dtype.

    Fields: ``reproj_error_px`` (xi_p) and ``rel_depth_error`` (xi_d), enormous for invalid
    pairs (module doc); ``reprojected_depth`` d' (meaningless for invalid pairs); ``in_frame``
    1.0 where q lies in front of the neighbour within the sampler's region (module doc), else
    0.0; ``valid`` bool (``Reprojection.valid``). The last two are None unless asked for.
    """

    reproj_error_px: torch.Tensor
    rel_depth_error: torch.Tensor
    reprojected_depth: torch.Tensor
    in_frame: torch.Tensor | None
    valid: torch.Tensor | None


def has_depth(depth: torch.Tensor) -> torch.Tensor:
    """Bool mask of pixels holding a usable depth (finite and > 0; NaN fails both tests)."""
    return (depth > 0) & (depth < float("inf"))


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


def as_float64(array, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A camera array as float64 numpy (from torch or numpy), shape-checked."""
    out = array.detach().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)
    out = out.astype(np.float64, copy=False)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    return out


def step(values: torch.Tensor) -> torch.Tensor:
    """1.0 where ``values`` > 0 else 0.0, in place (float arithmetic, see module doc)."""
    return values.ceil_().clamp_(0, 1)


class Neighbours:
    """N neighbour depth maps and their camera chains relative to one reference camera.

    ``src_depths`` (N, Hs, Ws); ``ref_K`` (3, 3), ``ref_cam_from_world`` (4, 4), ``src_K``
    (N, 3, 3), ``src_cam_from_world`` (N, 4, 4), torch or numpy. The maps are padded by one
    pixel of ``OFF_MAP`` at the top and left and two at the bottom and right, NaN and inf read
    as ``NO_DEPTH``, and all N are flattened into one vector.
    """

    def __init__(self, src_depths: torch.Tensor, ref_K, ref_cam_from_world, src_K,
                 src_cam_from_world):
        if src_depths.ndim != 3:
            raise ValueError(f"src_depths must be (N, Hs, Ws), got shape "
                             f"{tuple(src_depths.shape)}")
        num, self.height, self.width = (int(s) for s in src_depths.shape)
        K_ref = as_float64(ref_K, "ref_K", (3, 3))
        T_ref = as_float64(ref_cam_from_world, "ref_cam_from_world", (4, 4))
        K_src = as_float64(src_K, "src_K", (num, 3, 3))
        T_src = as_float64(src_cam_from_world, "src_cam_from_world", (num, 4, 4))
        src_from_ref = T_src @ np.linalg.inv(T_ref)
        A = K_src @ src_from_ref[:, :3, :3] @ np.linalg.inv(K_ref)
        b = K_src @ src_from_ref[:, :3, 3:4]
        e = K_ref @ np.linalg.inv(src_from_ref)[:, :3, 3:4]
        like = dict(dtype=src_depths.dtype, device=src_depths.device)
        self.projection = torch.as_tensor(np.concatenate([A, b], axis=2), **like)   # (N, 3, 4)
        self.epipoles = torch.as_tensor(e, **like)                                  # (N, 3, 1)
        self.spread_is_constant = (e[:, 2, 0] == 0).tolist()   # e_z = 0: xi_p / |1-k| is fixed
        self.padded_width = self.width + 3
        self.map_size = (self.height + 3) * self.padded_width
        maps = torch.nn.functional.pad(src_depths, (1, 2, 1, 2), value=OFF_MAP)
        self.maps = torch.nan_to_num_(maps.reshape(-1), nan=NO_DEPTH, posinf=NO_DEPTH,
                                      neginf=NO_DEPTH)
        # Index of image pixel (0, 0) (padded pixel (1, 1)) in each neighbour's part of maps.
        self.offsets = (torch.arange(num, device=src_depths.device) * self.map_size
                        + self.padded_width + 1).reshape(-1, 1)

    def __len__(self) -> int:
        return int(self.projection.shape[0])

    def blocks(self, num_pixels: int) -> Iterator[slice]:
        """Slices of neighbours to reproject together (module doc)."""
        if self.maps.device.type == "cpu":
            size = max(1, CPU_BLOCK_PAIRS // max(num_pixels, 1))
        else:
            size = len(self)
        return (slice(j, min(j + size, len(self))) for j in range(0, len(self), size))

    def reproject(self, pixels: Pixels, block: slice, sampling: Sampling,
                  surface_rel_depth: float, with_in_frame: bool = False,
                  with_valid: bool = False) -> PairErrors:
        """Errors of ``pixels`` through the neighbours of ``block`` (module doc)."""
        q = torch.matmul(self.projection[block], pixels.points)               # (G, 3, P)
        valid = q[:, 2] > MIN_DEPTH if with_valid else None
        qz = q[:, 2].clamp_min_(MIN_DEPTH)
        inv_qz = qz.reciprocal()
        qx, qy = q[:, 0].mul_(inv_qz), q[:, 1].mul_(inv_qz)
        offsets = self.offsets[block]
        if sampling == "nearest":
            s, in_frame = self._nearest(offsets, qx, qy, with_in_frame)
        else:
            s, in_frame = self._bilinear(offsets, qx, qy, qz, surface_rel_depth, with_in_frame)
        if valid is not None:
            valid &= s < NO_DEPTH / 2
        one_minus_k = torch.rsub(s.mul_(inv_qz), 1)
        e = self.epipoles[block]
        ex, ey, ez = e[:, 0], e[:, 1], e[:, 2]                                  # (G, 1) each
        depth_to_centre = ez - pixels.depth                                    # e_z - D
        reprojected = torch.addcmul(pixels.depth, one_minus_k, depth_to_centre)
        if valid is not None:
            valid &= reprojected > MIN_DEPTH
        scale = one_minus_k.abs_()                                             # |1 - k|
        if all(self.spread_is_constant[block]):
            reproj_error = scale * torch.hypot(ex, ey)
        else:
            reproj_error = torch.addcmul(ex, ez, pixels.x, value=-1).square_().add_(
                torch.addcmul(ey, ez, pixels.y, value=-1).square_()).sqrt_().mul_(scale)
        reproj_error.div_(reprojected.clamp_min(MIN_DEPTH))
        rel_depth_error = depth_to_centre.abs_().mul_(pixels.inv_depth).mul_(scale)
        return PairErrors(reproj_error_px=reproj_error, rel_depth_error=rel_depth_error,
                          reprojected_depth=reprojected, in_frame=in_frame, valid=valid)

    def _nearest(self, offsets: torch.Tensor, qx: torch.Tensor, qy: torch.Tensor,
                 with_in_frame: bool):
        """Depth at the pixel nearest (qx, qy) (G, P), sentinels where none; and in_frame."""
        col = qx.clamp(-1, self.width).round_()
        row = qy.clamp(-1, self.height).round_()
        s = self.maps.index_select(0, self._flat_index(row, col, offsets).reshape(-1))
        s = s.reshape(qx.shape)
        in_frame = step(torch.rsub(s, 1.5 * NO_DEPTH)) if with_in_frame else None  # s < 1.5e12
        return s.add_(step(torch.rsub(s, MIN_DEPTH)), alpha=NO_DEPTH), in_frame   # s <= 0

    def _bilinear(self, offsets: torch.Tensor, qx: torch.Tensor, qy: torch.Tensor,
                  qz: torch.Tensor, surface_rel_depth: float, with_in_frame: bool):
        """Surface-restricted bilinear depth at (qx, qy) (G, P) (module doc); and in_frame."""
        x = qx.clamp(-MIN_TAP_WEIGHT, self.width - 1 + MIN_TAP_WEIGHT)
        y = qy.clamp(-MIN_TAP_WEIGHT, self.height - 1 + MIN_TAP_WEIGHT)
        off_centres = (x - qx).abs_().add_((y - qy).abs_())          # > 0 outside the centres
        x0, y0 = x.floor(), y.floor()
        index = self._flat_index(y0, x0, offsets)
        fx, fy = x.sub_(x0), y.sub_(y0)
        gx, gy = 1 - fx, 1 - fy
        band = qz * surface_rel_depth
        width = self.padded_width
        numerator = denominator = None
        for shift, weight in ((0, gx * gy), (1, fx * gy), (width, gx * fy), (width + 1, fx * fy)):
            value = self.maps[shift:].index_select(0, index.reshape(-1)).reshape(qz.shape)
            weight.mul_(step(torch.sub(band, (value - qz).abs_())))   # |value - qz| < band
            if numerator is None:
                numerator, denominator = weight * value, weight
            else:
                numerator.addcmul_(weight, value)
                denominator.add_(weight)
        invalid = step(torch.rsub(denominator, MIN_TAP_WEIGHT).add_(off_centres, alpha=1e30))
        in_frame = torch.rsub(step(off_centres), 1) if with_in_frame else None
        s = numerator.div_(denominator.clamp_min_(MIN_TAP_WEIGHT))
        return s.add_(invalid, alpha=NO_DEPTH), in_frame

    def _flat_index(self, row: torch.Tensor, col: torch.Tensor,
                    offsets: torch.Tensor) -> torch.Tensor:
        """int64 index into ``maps`` of pixel (col, row) (in [-1, W] x [-1, H]) of each block
        row's neighbour."""
        if self.map_size <= 2 ** 24 or row.dtype == torch.float64:   # exact in the float dtype
            return torch.add(col, row, alpha=self.padded_width).long().add_(offsets)
        return row.long().mul_(self.padded_width).add_(col.long()).add_(offsets)


def reproject(ref_depth: torch.Tensor, ref_K, ref_cam_from_world, src_depths: torch.Tensor,
              src_K, src_cam_from_world, surface_rel_depth: float = 0.01,
              sampling: Sampling = "bilinear") -> Reprojection:
    """Reproject ``ref_depth`` (H, W) through each of ``src_depths`` (N, Hs, Ws) and back.

    ``ref_K`` (3, 3), ``ref_cam_from_world`` (4, 4), ``src_K`` (N, 3, 3), ``src_cam_from_world``
    (N, 4, 4): torch tensors or numpy arrays. ``sampling`` and ``surface_rel_depth``: how the
    neighbour's depth is read (module doc). Returns a ``Reprojection`` of (N, H, W) tensors on
    the depth's device and dtype (full grids, for inspection: ``filter_depth`` works on the
    compacted pixels directly).
    """
    check_inputs(ref_depth, src_depths)
    neighbours = Neighbours(src_depths, ref_K, ref_cam_from_world, src_K, src_cam_from_world)
    pixels = Pixels.of(ref_depth, has_depth(ref_depth))
    num, (height, width) = len(neighbours), ref_depth.shape
    pair = neighbours.reproject(pixels, slice(0, num), sampling, surface_rel_depth,
                                with_valid=True)
    ok = pair.valid
    valid = torch.zeros((num, height * width), dtype=torch.bool, device=ref_depth.device)
    valid[:, pixels.index] = ok
    inf = float("inf")

    def full(values: torch.Tensor, fill: float) -> torch.Tensor:
        out = ref_depth.new_full((num, height * width), fill)
        out[:, pixels.index] = torch.where(ok, values, fill)
        return out.reshape(num, height, width)

    return Reprojection(reproj_error_px=full(pair.reproj_error_px, inf),
                        rel_depth_error=full(pair.rel_depth_error, inf),
                        reprojected_depth=full(pair.reprojected_depth, 0.0),
                        valid=valid.reshape(num, height, width))


def check_inputs(ref_depth: torch.Tensor, src_depths: torch.Tensor) -> None:
    """ValueError unless ``ref_depth`` is (H, W) and ``src_depths`` (N, Hs, Ws) alike."""
    if ref_depth.ndim != 2:
        raise ValueError(f"ref_depth must be (H, W), got shape {tuple(ref_depth.shape)}")
    if src_depths.ndim != 3:
        raise ValueError(f"src_depths must be (N, Hs, Ws), got shape {tuple(src_depths.shape)}")
    if src_depths.dtype != ref_depth.dtype or src_depths.device != ref_depth.device:
        raise ValueError("src_depths must share ref_depth's dtype and device, got "
                         f"{src_depths.dtype}/{src_depths.device} vs "
                         f"{ref_depth.dtype}/{ref_depth.device}")
