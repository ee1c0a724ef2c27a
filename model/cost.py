"""Multi-view cost aggregation: variance (MVSNet, the paper) or the released per-view gate.

Both map reference features (B, C, H, W) and warped source features (B, N, C, H, W) to a cost
(B, C, H, W) where lower means better agreement.
"""

from __future__ import annotations

import torch
from torch import nn

from model.layers import ConvGnRelu, group_norm


class VarianceCost(nn.Module):
    """Mean squared deviation over all views (reference included) per channel."""

    def forward(self, ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        views = torch.cat([ref[:, None], warped], dim=1)
        return views.var(dim=1, unbiased=False)


class Residual1x1(nn.Module):
    """x + (conv1x1-GN-ReLU-conv1x1-GN)(x), then ReLU."""

    def __init__(self, channels: int):
        super().__init__()
        self.stem = nn.Sequential(ConvGnRelu(channels, channels, kernel_size=1),
                                  nn.Conv2d(channels, channels, 1), group_norm(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.stem(x))


class ViewGate(nn.Module):
    """Visibility weight in (0, 1) per source view and pixel from its squared difference.

    (B*N, C, H, W) -> (B*N, 1, H, W): sigmoid(conv1x1(Residual1x1(ConvGR(C -> 4, 3x3)))).
    """

    def __init__(self, channels: int, hidden: int = 4):
        super().__init__()
        self.layers = nn.Sequential(ConvGnRelu(channels, hidden), Residual1x1(hidden),
                                    nn.Conv2d(hidden, 1, 1))

    def forward(self, squared_difference: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.layers(squared_difference))


class GatedCost(nn.Module):
    """Mean over source views j of (w_j + 1) * (warped_j - ref)^2, w_j from a ``ViewGate``."""

    def __init__(self, gate: ViewGate):
        super().__init__()
        self.gate = gate

    def forward(self, ref: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        B, N, C, H, W = warped.shape
        sq = (warped - ref[:, None]) ** 2
        w = self.gate(sq.reshape(B * N, C, H, W)).view(B, N, 1, H, W)
        return ((w + 1.0) * sq).mean(dim=1)
