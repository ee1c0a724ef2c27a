"""Depth hypotheses: D fronto-parallel planes per view, uniform in depth or in inverse depth.

Convention: hypotheses are ascending in depth (near to far) for both spacings, and the
recurrence of HU-LSTM steps through them in that order in training and inference alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

MIN_DEPTHS, MAX_DEPTHS = 2, 1024


@dataclass(frozen=True)
class DepthSampling:
    """How a view's [depth_min, depth_max] is sampled."""

    num_depths: int = 128
    """Number of hypotheses D (the network is meant for 32-512)."""
    spacing: Literal["depth", "inverse_depth"] = "inverse_depth"
    """Uniform steps in depth, or in 1/depth (the paper's test setting)."""

    def __post_init__(self):
        if not MIN_DEPTHS <= self.num_depths <= MAX_DEPTHS:
            raise ValueError(f"num_depths must be in [{MIN_DEPTHS}, {MAX_DEPTHS}], got {self.num_depths}")

    def _to_axis(self, depth: torch.Tensor) -> torch.Tensor:
        return depth if self.spacing == "depth" else 1.0 / depth

    def hypotheses(self, depth_min: torch.Tensor, depth_max: torch.Tensor) -> torch.Tensor:
        """(B,) ranges -> (B, D) ascending depths, dtype of the inputs."""
        if torch.any(depth_min <= 0) or torch.any(depth_max <= depth_min):
            raise ValueError("depth ranges must satisfy 0 < depth_min < depth_max, got "
                             f"{depth_min.tolist()} .. {depth_max.tolist()}")
        t = torch.linspace(0.0, 1.0, self.num_depths, dtype=depth_min.dtype, device=depth_min.device)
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
        pos = (self._to_axis(safe) - a) / (b - a) * (self.num_depths - 1)
        index = torch.round(pos)
        valid = (depth > 0) & (index >= 0) & (index <= self.num_depths - 1)
        return index.clamp(0, self.num_depths - 1).long(), valid
