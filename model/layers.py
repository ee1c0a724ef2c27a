"""Small building blocks shared by DRENet, the view gate and HU-LSTM.

Precision: under autocast the convolutions run in the reduced dtype, while every GroupNorm takes
its statistics and normalises in float32 (``GroupNorm32``) whatever dtype its input has.

Inside ``torch.compile`` some blocks take a form that inductor turns into fast loops (same
results to float32 rounding): ``tanh`` / ``sigmoid`` as a rational function, ``PointwiseConv2d``
as a sum over input channels, and the ``Planes`` form of few-channel maps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

Planes = list[torch.Tensor]
"""A map of few channels as one (B, H, W) tensor per channel: the compiled step's form of the
view gate's 4-channel maps, whose element-wise work then vectorises over pixels (stored
channels-last, 4 channels would fill 4 of a vector register's 16 lanes)."""

# tanh(x) ~ x P(x^2) / Q(x^2) on |x| <= 9 (and +-1 beyond): a rational fit made for this project
# (weighted least squares towards minimax); max error 8e-7 in float32 against float64 tanh.
_TANH_CLAMP = 9.0
_TANH_P = (0.9999976335381756, 0.12606955001029815, 0.002592428503772841, 6.430077981811614e-06,
           -4.934851373641635e-09)
_TANH_Q = (1.0, 0.459394825245251, 0.02239880696709234, 0.00018376186533981904)


def _horner(coefficients: tuple[float, ...], u: torch.Tensor) -> torch.Tensor:
    out = torch.full_like(u, coefficients[-1])
    for c in coefficients[-2::-1]:
        out = out * u + c
    return out


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``torch.tanh``; inside ``torch.compile`` a rational approximation (error < 1e-6) that
    compiles to a few multiply-adds and one division, 2.4x faster there than inductor's tanh."""
    if not torch.compiler.is_compiling():
        return torch.tanh(x)
    x = x.clamp(-_TANH_CLAMP, _TANH_CLAMP)
    u = x * x
    return x * _horner(_TANH_P, u) / _horner(_TANH_Q, u)


def sigmoid(x: torch.Tensor) -> torch.Tensor:
    """``torch.sigmoid``; inside ``torch.compile`` 0.5 + 0.5 tanh(x / 2) with ``tanh`` above."""
    if not torch.compiler.is_compiling():
        return torch.sigmoid(x)
    return 0.5 + 0.5 * tanh(0.5 * x)


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype convolutions of ``x`` run in: autocast's where it is on for x's device, else x's."""
    if torch.is_autocast_enabled(x.device.type):
        return torch.get_autocast_dtype(x.device.type)
    return x.dtype


class GroupNorm32(nn.GroupNorm):
    """``nn.GroupNorm`` computed in float32: (B, C, H, W) of any float dtype -> float32."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.group_norm(x.float(), self.num_groups, self.weight, self.bias, self.eps)

    def forward_planes(self, planes: Planes) -> Planes:
        """The same on ``Planes`` (one pass for each group's sum and sum of squares)."""
        size = len(planes) // self.num_groups
        out = []
        for start in range(0, len(planes), size):
            group = [p.float() for p in planes[start:start + size]]
            count = size * group[0].shape[-2] * group[0].shape[-1]
            mean = sum(group).sum(dim=(-2, -1), keepdim=True) / count
            mean_sq = sum(p * p for p in group).sum(dim=(-2, -1), keepdim=True) / count
            scale = torch.rsqrt((mean_sq - mean * mean).clamp_min(0.0) + self.eps)
            out += [(p - mean) * (scale * self.weight[start + k]) + self.bias[start + k]
                    for k, p in enumerate(group)]
        return out


def group_norm(channels: int) -> GroupNorm32:
    """GroupNorm with ``max(1, channels // 8)`` groups (the released code's rule)."""
    return GroupNorm32(max(1, channels // 8), channels)


class PointwiseConv2d(nn.Conv2d):
    """A 1x1 ``nn.Conv2d``; inside ``torch.compile`` written as a sum over input channels, which
    inductor fuses with the element-wise work around it (the view gate's 4-channel 1x1 convs
    would each be a separate library call with its own pass over memory)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(in_channels, out_channels, 1)

    def forward_planes(self, planes: Planes) -> Planes:
        """The conv on ``Planes``, in float32."""
        w = self.weight[:, :, 0, 0]
        return [sum((p.float() * w[o, i] for i, p in enumerate(planes)), self.bias[o])
                for o in range(self.out_channels)]


def conv2d(in_channels: int, out_channels: int, kernel_size: int, dilation: int = 1) -> nn.Conv2d:
    """A stride-1 'same' conv: ``PointwiseConv2d`` for 1x1, else ``nn.Conv2d``."""
    if kernel_size == 1:
        return PointwiseConv2d(in_channels, out_channels)
    padding = dilation * (kernel_size - 1) // 2
    return nn.Conv2d(in_channels, out_channels, kernel_size, padding=padding, dilation=dilation)


class ConvGnRelu(nn.Sequential):
    """ConvGR: conv (stride 1, 'same' padding) + GroupNorm + ReLU. (B, Cin, H, W) -> (B, Cout, H, W)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, dilation: int = 1):
        super().__init__(
            conv2d(in_channels, out_channels, kernel_size, dilation),
            group_norm(out_channels),
            nn.ReLU(inplace=True),
        )


class UpConvGnRelu(nn.Module):
    """Transposed 3x3 conv, stride 2 (exactly doubles H and W) + GroupNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.ConvTranspose2d(in_channels, out_channels, 3, stride=2, padding=1,
                                       output_padding=1)
        self.gn = group_norm(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x):
        return self.relu(self.gn(self.conv(x)))
