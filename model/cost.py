"""Multi-view cost aggregation: variance (MVSNet, the paper) or the released per-view gate.

Both map reference features (B, C, H, W) and the warped source features, given as an iterable of
chunks of views (B, n, C, H, W) (one view per chunk, or all of them in one), to a cost
(B, C, H, W) where lower means better agreement. Consuming views chunk by chunk keeps memory
that of one chunk. Without autograd, ``GatedCost`` overwrites each chunk it is given (it is meant
to be fed fresh maps from a generator, as ``DHRMVSNet.step`` does), so no copy of it is made.

Precision: under autocast the convolutions of the gate run in reduced precision, while the
differences to the reference, their squares, the gate's normalisations and sigmoid and the sum
over views stay float32 (the cost of a good match is a small difference of large features).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from model.layers import ConvGnRelu, Planes, PointwiseConv2d, compute_dtype, group_norm, sigmoid


class VarianceCost(nn.Module):
    """Mean squared deviation over all views (reference included) per channel."""

    def forward(self, ref: torch.Tensor, warped: Iterable[torch.Tensor]) -> torch.Tensor:
        ref = ref.float()
        total, total_sq, count = ref.clone(), ref * ref, 1
        for chunk in warped:
            for k in range(chunk.shape[1]):
                view = chunk[:, k].float()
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
                                  PointwiseConv2d(channels, channels), group_norm(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x + self.stem(x))

    def forward_planes(self, planes: Planes) -> Planes:
        """The same on ``Planes`` (float32)."""
        (conv0, norm0, _), conv1, norm1 = self.stem
        y = [torch.relu(p) for p in norm0.forward_planes(conv0.forward_planes(planes))]
        y = norm1.forward_planes(conv1.forward_planes(y))
        return [torch.relu(a + b) for a, b in zip(planes, y)]


class ViewGate(nn.Module):
    """Visibility weight in (0, 1) per source view and pixel from its squared difference.

    (B, C, H, W) -> (B, 1, H, W): sigmoid(conv1x1(Residual1x1(ConvGR(C -> 4, 3x3)))), float32.
    """

    def __init__(self, channels: int, hidden: int = 4):
        super().__init__()
        self.layers = nn.Sequential(ConvGnRelu(channels, hidden), Residual1x1(hidden),
                                    PointwiseConv2d(hidden, 1))

    def forward(self, squared_difference: torch.Tensor) -> torch.Tensor:
        if not torch.compiler.is_compiling():
            return sigmoid(self.layers(squared_difference).float())
        (conv, norm, _), residual, head = self.layers
        planes = [torch.relu(p) for p in norm.forward_planes(list(conv(squared_difference).unbind(1)))]
        return sigmoid(head.forward_planes(residual.forward_planes(planes))[0])[:, None]


class GatedCost(nn.Module):
    """Mean over source views j of (w_j + 1) * (warped_j - ref)^2, w_j from a ``ViewGate``."""

    def __init__(self, gate: ViewGate):
        super().__init__()
        self.gate = gate

    def forward(self, ref: torch.Tensor, warped: Iterable[torch.Tensor]) -> torch.Tensor:
        total, count = None, 0
        ref = ref.float()
        in_place = not (torch.is_grad_enabled() or torch.compiler.is_compiling())
        for chunk in warped:
            B, n = chunk.shape[:2]
            views = chunk.flatten(0, 1)                                      # (B n, C, H, W)
            refs = ref if n == 1 else ref[:, None].expand(-1, n, -1, -1, -1).flatten(0, 1)
            if in_place:   # the chunk is a fresh map that nothing else holds
                sq = views.sub_(refs).square_()
                term = sq.mul_(self.gate(sq).add_(1.0))
            else:
                sq = (views.float() - refs).square().to(compute_dtype(views))
                term = sq.float() * (self.gate(sq) + 1.0)
            term = term if n == 1 else term.unflatten(0, (B, n)).sum(1)
            total = term if total is None else total.add_(term)
            del chunk, views, sq, term   # the loop variable would keep this chunk into the next
            count += n
        if total is None:
            raise ValueError("GatedCost needs at least one source view")
        return total.div_(count)
