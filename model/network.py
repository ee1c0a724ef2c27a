"""DH-RMVSNet: DRENet features, homography warping, cost aggregation, HU-LSTM (paper §4).

Both entry points share ``step`` (one depth hypothesis):
- ``forward`` (training) returns all D logits (B, D, H, W) for the cross-entropy loss;
- ``model.inference.estimate_depth`` streams through depth keeping only recurrent state and a
  running arg-max, so its memory does not grow with D.

Shapes: images (B, V, 3, H, W) with view 0 the reference; K (B, V, 3, 3); cam_from_world
(B, V, 4, 4); depth_hypotheses (B, D) ascending. H and W must be multiples of 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from model.config import ModelConfig
from model.cost import GatedCost, VarianceCost, ViewGate
from model.drenet import DRENet
from model.hu_lstm import HULSTM, LSTMState, is_channels_last
from model.warping import BilinearTaps, HomographyWarper

SIZE_MULTIPLE = 4


def check_views(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor) -> None:
    """Raise ValueError unless images (B, V, 3, H, W), K (B, V, 3, 3) and cam_from_world
    (B, V, 4, 4) agree, with V >= 2 (a reference and at least one source)."""
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
    B, V = images.shape[:2]
    if V < 2:
        raise ValueError(f"need a reference and at least one source view, got V={V}")
    if tuple(K.shape) != (B, V, 3, 3) or tuple(cam_from_world.shape) != (B, V, 4, 4):
        raise ValueError(f"for images {tuple(images.shape)} expected K {(B, V, 3, 3)} and "
                         f"cam_from_world {(B, V, 4, 4)}, got {tuple(K.shape)} and "
                         f"{tuple(cam_from_world.shape)}")


def check_inputs(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor) -> None:
    """``check_views``, and H, W multiples of 4 (the U-Net pools twice)."""
    check_views(images, K, cam_from_world)
    H, W = images.shape[-2:]
    if H % SIZE_MULTIPLE or W % SIZE_MULTIPLE:
        raise ValueError(f"image size {W}x{H} is not supported: width and height must be multiples "
                         f"of {SIZE_MULTIPLE} (e.g. {W - W % SIZE_MULTIPLE}x{H - H % SIZE_MULTIPLE}); "
                         "read the scene with a max size to resize and crop")


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """Per image and channel zero mean, unit variance: (B, V, 3, H, W) -> same (exposure invariant)."""
    images = images.float()
    mean = images.mean(dim=(-2, -1), keepdim=True)
    std = images.std(dim=(-2, -1), keepdim=True)
    return (images - mean) / (std + 1e-5)


def _stacked_like(features: torch.Tensor, views: int, border: int) -> torch.Tensor:
    """Zeros (B, views, C, H + 2 border, W + 2 border) for per-view maps like ``features``
    (B, C, H, W); stored (B, views, H', W', C) when ``features`` is channels-last, so each view
    stays channels-last."""
    B, C, H, W = features.shape
    H, W = H + 2 * border, W + 2 * border
    if is_channels_last(features):
        return features.new_zeros((B, views, H, W, C)).permute(0, 1, 4, 2, 3)
    return features.new_zeros((B, views, C, H, W))


@dataclass
class SweepContext:
    """Per-batch state that does not change along depth: features and the warper."""

    ref_features: torch.Tensor                  # (B, C, H, W) float32
    src_features: torch.Tensor                  # (B, N, C, H + 2b, W + 2b) float32, N source
                                                # views, b = warper.border zero pixels around
    warper: HomographyWarper


class DHRMVSNet(nn.Module):
    """The network. Parts are chosen by ``ModelConfig``; see module docstring for shapes."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        channels = config.feature.out_channels
        self.features = DRENet(config.feature)
        self.cost = GatedCost(ViewGate(channels)) if config.view_gate else VarianceCost()
        self.regularizer = HULSTM(channels, config.regularizer)

    def prepare(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                source_border: int = 0, extract=None) -> SweepContext:
        """Extract features of all views once and precompute the warps. The source features get
        a zero border of ``source_border`` pixels (the compiled gather needs 2,
        ``model.warping.MIN_GATHER_BORDER``). ``extract``: the feature extractor to run per view,
        (B, 3, H, W) -> (B, C, H, W) (default ``self.features``; a compiled one, say)."""
        extract = extract or self.features
        check_inputs(images, K, cam_from_world)
        B, V, _, H, W = images.shape
        normalized = normalize_images(images)
        # One view at a time, each written into the stacked source tensor as it comes, the
        # reference last: the peak is the sources' features and one view's DRENet activations.
        src = inside = None
        for v in range(1, V):
            features = extract(normalized[:, v])
            if src is None:
                src = _stacked_like(features, V - 1, source_border)
                inside = src[..., source_border:source_border + H, source_border:source_border + W]
            inside[:, v - 1] = features
            del features
        ref = extract(normalized[:, 0])
        warper = HomographyWarper(K, cam_from_world, H, W, dtype=torch.float32, border=source_border)
        return SweepContext(ref, src, warper)

    def step(self, context: SweepContext, depth: torch.Tensor,
             states: list[LSTMState] | None = None, taps: BilinearTaps | None = None
             ) -> tuple[torch.Tensor, list[LSTMState]]:
        """Logit (B, H, W) float32 for the plane ``depth`` (B,) and the updated recurrent state.
        ``taps``: ``context.warper.bilinear_taps(depth)``, when computed beforehand (compiled,
        the warp is faster with them computed in a graph of their own)."""
        warped = context.warper.warp_in_chunks(context.src_features, depth, taps)
        cost = self.cost(context.ref_features, warped).neg_()
        return self.regularizer.step(cost, states)

    def initial_states(self, context: SweepContext) -> list[LSTMState]:
        """The recurrent state before the first depth step (zeros; ``step`` with None is the same)."""
        return self.regularizer.initial_states(context.ref_features)

    def forward(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                depth_hypotheses: torch.Tensor) -> torch.Tensor:
        """Training path: logits (B, D, H, W) over the ascending ``depth_hypotheses`` (B, D)."""
        context = self.prepare(images, K, cam_from_world)
        states, logits = None, []
        for i in range(depth_hypotheses.shape[1]):
            logit, states = self.step(context, depth_hypotheses[:, i], states)
            logits.append(logit)
        return torch.stack(logits, dim=1)
