"""Typed architecture configs for DH-RMVSNet (presets in ``configs/model_*.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class FeatureConfig:
    """DRENet widths (paper table 1; REFERENCE §2 for the released widths)."""

    stem_channels: tuple[int, int] = (16, 32)
    """Output channels of the two plain 3x3 layers 2D0_0 and 2D0_1."""
    channels: int = 32
    """Channels of the dilated layers 2D0_2 ... 2D2_2."""
    out_channels: int = 32
    """Channels of the feature map F."""
    head: Literal["conv", "conv_gn_relu"] = "conv"
    """Last layer over the concatenated branches: a plain conv (released) or ConvGR (paper table)."""


@dataclass(frozen=True)
class RegularizerConfig:
    """HU-LSTM hidden widths of cells 0-4 (full, 1/2, 1/4, 1/2, full resolution)."""

    hidden_channels: tuple[int, int, int, int, int] = (16, 16, 16, 16, 8)
    cost_skip: bool = False
    """Add ``-mean_c(cost)`` times a learnable scale (init 1) to the logit: an untrained net then
    ranks depths like a plane sweep on its features. False in both paper presets."""


@dataclass(frozen=True)
class ModelConfig:
    """The whole DH-RMVSNet: features, per-view gate, HU-LSTM."""

    feature: FeatureConfig = field(default_factory=FeatureConfig)
    regularizer: RegularizerConfig = field(default_factory=RegularizerConfig)
    view_gate: bool = True
    """Released code's per-source-view visibility gate re-weighting squared differences."""
