"""DRENet: dense receptive expansion features at full resolution (paper §4.1, table 1).

Two plain 3x3 ConvGR layers, a dilation-2 layer, then three branches (dilation 1, 3, 4 followed by
a 3x3 layer, the first branch a single 3x3 layer) whose outputs are concatenated and mixed by a
final 3x3 layer. Every layer has stride 1: (B, 3, H, W) -> (B, C, H, W).
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import FeatureConfig
from model.layers import ConvGnRelu


class DRENet(nn.Module):
    """Shared-weight feature extractor. ``forward(images (B, 3, H, W)) -> (B, out_channels, H, W)``."""

    def __init__(self, config: FeatureConfig):
        super().__init__()
        c0, c1 = config.stem_channels
        c = config.channels
        self.conv0_0 = ConvGnRelu(3, c0)
        self.conv0_1 = ConvGnRelu(c0, c1)
        self.conv0_2 = ConvGnRelu(c1, c, dilation=2)
        self.conv0_3 = ConvGnRelu(c, c)
        self.conv1_1 = ConvGnRelu(c, c, dilation=3)
        self.conv1_2 = ConvGnRelu(c, c)
        self.conv2_1 = ConvGnRelu(c, c, dilation=4)
        self.conv2_2 = ConvGnRelu(c, c)
        if config.head == "conv":
            self.head = nn.Conv2d(3 * c, config.out_channels, 3, padding=1)
        else:
            self.head = ConvGnRelu(3 * c, config.out_channels)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.conv0_2(self.conv0_1(self.conv0_0(images)))
        branches = (
            self.conv0_3(x),
            self.conv1_2(self.conv1_1(x)),
            self.conv2_2(self.conv2_1(x)),
        )
        return self.head(torch.cat(branches, dim=1))
