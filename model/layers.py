"""Small building blocks shared by DRENet, the view gate and HU-LSTM."""

from __future__ import annotations

from torch import nn


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with ``max(1, channels // 8)`` groups (the released code's rule)."""
    return nn.GroupNorm(max(1, channels // 8), channels)


class ConvGnRelu(nn.Sequential):
    """ConvGR: conv (stride 1, 'same' padding) + GroupNorm + ReLU. (B, Cin, H, W) -> (B, Cout, H, W)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, dilation: int = 1):
        padding = dilation * (kernel_size - 1) // 2
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, padding=padding, dilation=dilation),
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
