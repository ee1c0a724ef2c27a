"""Multi-view cost aggregation: variance (MVSNet, the paper) or the released per-view gate.

Both map reference features (B, C, H, W) and the warped source features, given one view at a
time as an iterable of (B, C, H, W) maps, to a cost (B, C, H, W) where lower means better
agreement. Consuming views one by one keeps memory independent of the number of views.
Without autograd, ``GatedCost`` overwrites each warped map it is given (it is meant to be fed
fresh maps from a generator, as ``DHRMVSNet.step`` does), so no copy of it is made.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from model.layers import ConvGnRelu, group_norm


class VarianceCost(nn.Module):
    """Mean squared deviation over all views (reference included) per channel."""

    def forward(self, ref: torch.Tensor, warped: Iterable[torch.Tensor]) -> torch.Tensor:
        total, total_sq, count = ref.clone(), ref * ref, 1
        for view in warped:
            total += view
            total_sq.addcmul_(view, view)
            count += 1
        mean = total.div_(count)
        return total_sq.div_(count).addcmul_(mean, mean, value=-1.0).clamp_(min=0.0)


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

    (B, C, H, W) -> (B, 1, H, W): sigmoid(conv1x1(Residual1x1(ConvGR(C -> 4, 3x3)))).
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

    def forward(self, ref: torch.Tensor, warped: Iterable[torch.Tensor]) -> torch.Tensor:
        total, count = None, 0
        for view in warped:
            if torch.is_grad_enabled():
                sq = (view - ref).square()
                term = sq * (self.gate(sq) + 1.0)
            else:   # in place: the warped view is a fresh map that nothing else holds
                sq = view.sub_(ref).square_()
                term = sq.mul_(self.gate(sq).add_(1.0))
            total = term if total is None else total.add_(term)
            del view, sq, term    # the loop variable would keep this view alive into the next
            count += 1
        if total is None:
            raise ValueError("GatedCost needs at least one source view")
        return total.div_(count)
