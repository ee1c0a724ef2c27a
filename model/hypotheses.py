"""Depth hypotheses: D fronto-parallel planes per view, uniform in depth or in inverse depth.

Convention: hypotheses are ascending in depth (near to far) for both spacings, and the
recurrence of HU-LSTM steps through them in that order in training and inference alike.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

MIN_DEPTHS, MAX_DEPTHS = 2, 1024
AUTO_MIN_DEPTHS = 32        # "auto" never samples fewer planes (the network is meant for 32-512)


@dataclass(frozen=True)
class DepthSampling:
    """How a view's [depth_min, depth_max] is sampled."""

    num_depths: int | Literal["auto"] = 128
    """Number of hypotheses D (the network is meant for 32-512), or "auto": per view, enough
    that one step moves a source pixel by about ``pixels_per_step`` along its epipolar line
    (``resolved``), so that D follows the image size and the depth range."""
    spacing: Literal["depth", "inverse_depth"] = "inverse_depth"
    """Uniform steps in depth, or in 1/depth (the paper's test setting)."""
    pixels_per_step: float = 1.0
    """With "auto": the epipolar shift of one step, in source pixels."""
    max_depths: int = 512
    """With "auto": the cap on D (time grows linearly with D, memory does not)."""

    def __post_init__(self):
        if self.num_depths != "auto" and not (isinstance(self.num_depths, int)
                                              and MIN_DEPTHS <= self.num_depths <= MAX_DEPTHS):
            raise ValueError(f"num_depths must be 'auto' or in [{MIN_DEPTHS}, {MAX_DEPTHS}], "
                             f"got {self.num_depths!r}")
        if not AUTO_MIN_DEPTHS <= self.max_depths <= MAX_DEPTHS:
            raise ValueError(f"max_depths must be in [{AUTO_MIN_DEPTHS}, {MAX_DEPTHS}], "
                             f"got {self.max_depths}")
        if not self.pixels_per_step > 0:
            raise ValueError(f"pixels_per_step must be > 0, got {self.pixels_per_step}")

    @property
    def is_auto(self) -> bool:
        return self.num_depths == "auto"

    def resolved(self, span_px: float) -> "DepthSampling":
        """This sampling with a concrete D for a view whose depth range spans ``span_px`` source
        pixels along the epipolar line (``epipolar_span_px``): ``span / pixels_per_step + 1``
        planes, within [AUTO_MIN_DEPTHS, max_depths]. A fixed D is returned as it is."""
        if not self.is_auto:
            return self
        wanted = int(np.ceil(span_px / self.pixels_per_step)) + 1 if np.isfinite(span_px) else 0
        return replace(self, num_depths=int(np.clip(wanted, AUTO_MIN_DEPTHS, self.max_depths)))

    def for_view(self, K, cam_from_world, depth_min: float, depth_max: float, width: int,
                 height: int) -> "DepthSampling":
        """``resolved`` for the view whose cameras (reference first) and depth range these are:
        the epipolar span comes from ``epipolar_span_px``; a fixed D is returned as it is."""
        if not self.is_auto:
            return self
        return self.resolved(epipolar_span_px(K, cam_from_world, depth_min, depth_max, width,
                                              height))

    def _count(self) -> int:
        if self.is_auto:
            raise ValueError("num_depths 'auto' is resolved per view first "
                             "(DepthSampling.resolved(epipolar_span_px(...)))")
        return int(self.num_depths)

    def _to_axis(self, depth: torch.Tensor) -> torch.Tensor:
        return depth if self.spacing == "depth" else 1.0 / depth

    def hypotheses(self, depth_min: torch.Tensor, depth_max: torch.Tensor) -> torch.Tensor:
        """(B,) ranges -> (B, D) ascending depths, dtype of the inputs."""
        if torch.any(depth_min <= 0) or torch.any(depth_max <= depth_min):
            raise ValueError("depth ranges must satisfy 0 < depth_min < depth_max, got "
                             f"{depth_min.tolist()} .. {depth_max.tolist()}")
        t = torch.linspace(0.0, 1.0, self._count(), dtype=depth_min.dtype, device=depth_min.device)
        a, b = self._to_axis(depth_min)[:, None], self._to_axis(depth_max)[:, None]
        return self._from_axis(a + (b - a) * t)

    def _from_axis(self, value: torch.Tensor) -> torch.Tensor:
        return value if self.spacing == "depth" else 1.0 / value

    def bin_index(self, depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest hypothesis of ``depth`` (B, H, W) (0 = invalid) -> (index long, valid bool).

        Valid where depth > 0 and within half a step of the sampled range.
        """
        view = (-1,) + (1,) * (depth.ndim - 1)
        a = self._to_axis(depth_min).view(view)
        b = self._to_axis(depth_max).view(view)
        safe = torch.where(depth > 0, depth, torch.ones_like(depth))
        count = self._count()
        pos = (self._to_axis(safe) - a) / (b - a) * (count - 1)
        index = torch.round(pos)
        valid = (depth > 0) & (index >= 0) & (index <= count - 1)
        return index.clamp(0, count - 1).long(), valid


def epipolar_span_px(K: np.ndarray, cam_from_world: np.ndarray, depth_min: float,
                     depth_max: float, width: int, height: int, grid: int = 5) -> float:
    """How far a reference pixel moves in the source views when its depth goes from
    ``depth_min`` to ``depth_max``: over a ``grid`` x ``grid`` lattice of reference pixels, the
    median length of the projected segment in each source, and the largest over the sources
    (the source with the widest baseline sets the finest step). NaN when no segment is in front
    of any source.

    ``K`` (V, 3, 3) and ``cam_from_world`` (V, 4, 4), reference first (the network's order,
    pixel centres at integer coordinates).
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cam_from_world, dtype=np.float64)
    u, v = np.meshgrid(np.linspace(0, width - 1, grid), np.linspace(0, height - 1, grid))
    rays = np.linalg.inv(K[0]) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])   # (3, G)
    world_from_ref = np.linalg.inv(T[0])
    spans = []
    for k in range(1, len(K)):
        src_from_ref = T[k] @ world_from_ref
        ends = []
        for depth in (depth_min, depth_max):
            cam = src_from_ref[:3, :3] @ (rays * depth) + src_from_ref[:3, 3:]
            ends.append(cam)
        front = (ends[0][2] > 0) & (ends[1][2] > 0)
        if not front.any():
            continue
        pix = [(K[k] @ e)[:2, front] / e[2, front] for e in ends]
        spans.append(float(np.median(np.linalg.norm(pix[1] - pix[0], axis=0))))
    return max(spans) if spans else float("nan")
