"""DRENet: dense receptive expansion features at full resolution (paper §4.1, table 1).

Two plain 3x3 ConvGR layers, a dilation-2 layer, then three branches (dilation 1, 3, 4 followed by
a 3x3 layer, the first branch a single 3x3 layer) whose outputs are concatenated and mixed by a
final 3x3 layer. Every layer has stride 1: (B, 3, H, W) -> (B, C, H, W).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.config import FeatureConfig
from model.layers import ConvGnRelu, group_norm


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
        self.head = nn.Conv2d(3 * c, config.out_channels, 3, padding=1)
        if config.head == "conv":
            self.head_activation = nn.Identity()
        else:
            self.head_activation = nn.Sequential(group_norm(config.out_channels), nn.ReLU(inplace=True))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.conv0_2(self.conv0_1(self.conv0_0(images)))
        w0, w1, w2 = self.head.weight.split(self.conv0_3[0].out_channels, dim=1)
        out = F.conv2d(self.conv0_3(x), w0, self.head.bias, padding=1).float()
        out = out.add_(F.conv2d(self.conv1_2(self.conv1_1(x)), w1, padding=1).float())
        out = out.add_(F.conv2d(self.conv2_2(self.conv2_1(x)), w2, padding=1).float())
        return self.head_activation(out).float()
