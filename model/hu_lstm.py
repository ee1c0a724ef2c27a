"""HU-LSTM: a 2D U-Net whose every layer is a ConvLSTM cell, stepped along the depth axis (§4.2).

Per depth step i it maps a cost map (B, C, H, W) to a logit (B, 1, H, W), carrying (h, c) of the
five cells between steps:

    cell0 (H) -> maxpool -> cell1 (H/2) -> maxpool -> cell2 (H/4) -> up x2 -> [., h1] -> cell3 (H/2)
    -> up x2 -> [., h0] -> cell4 (H) -> 3x3 conv -> logit

Recurrent state is sized from the input at the first step, so H and W need only be multiples of 4.

Precision: under autocast the convolutions run in the reduced dtype; the gate non-linearities,
the cell state c and h are float32, and so is the logit (its 3x3 conv runs in float32: the
streaming arg-max and the sub-step refinement compare logits of neighbouring depths).
Layout: the state takes the memory format of the cell's input (channels-last stays so).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from model.config import RegularizerConfig
from model.layers import UpConvGnRelu, compute_dtype, sigmoid, tanh

LSTMState = tuple[torch.Tensor, torch.Tensor]

# Inference computes ConvLSTM gates for about 1 / BANDS of the rows at a time, in bands of at
# least MIN_BAND_PIXELS pixels.
BANDS = 8
MIN_BAND_PIXELS = 1 << 14


class ConvLSTMCell(nn.Module):
    """ConvLSTM cell; one 3x3 conv over [x, h] gives the gates in the order i, f, o, g.

    ``forward(x, state ((B, Ch, H, W), (B, Ch, H, W)) or None) -> (h, c)`` with x a
    (B, Cin, H, W) map or a sequence of maps whose channels add up to Cin (the U-Net's skip
    concatenation, done here); c = f * c_prev + i * g, h = o * tanh(c). Without autograd
    (inference) the state tensors are updated in place and returned, so stepping allocates no
    new state, and the gates are computed a band of rows at a time (``band_rows``): the [x, h]
    input and the 4 * Ch gate maps then exist for one band only, not the whole image (at full
    resolution they are the largest tensors of a depth step).
    """

    def __init__(self, in_channels: int, hidden_channels: int):
        super().__init__()
        self.hidden_channels = hidden_channels
        self.conv = nn.Conv2d(in_channels + hidden_channels, 4 * hidden_channels, 3, padding=1)

    def forward(self, x: torch.Tensor | Sequence[torch.Tensor], state: LSTMState | None
                ) -> LSTMState:
        pieces = [x] if isinstance(x, torch.Tensor) else list(x)
        if state is None:
            state = zero_state(pieces[0], self.hidden_channels, *pieces[0].shape[-2:])
        h_prev, c_prev = state
        if not (torch.is_grad_enabled() or torch.compiler.is_compiling()):
            return self._step_in_bands(pieces, h_prev, c_prev)
        dtype = compute_dtype(pieces[0])
        gates = self.conv(torch.cat([p.to(dtype) for p in (*pieces, h_prev)], dim=1)).float()
        n = self.hidden_channels
        i, f, o = sigmoid(gates[:, :3 * n]).split(n, dim=1)
        g = tanh(gates[:, 3 * n:])
        c = torch.addcmul(f * c_prev, i, g)
        return o * tanh(c), c

    def _step_in_bands(self, pieces: list[torch.Tensor], h: torch.Tensor, c: torch.Tensor
                       ) -> LSTMState:
        """Inference: the arithmetic of ``forward`` in place, band by band, top to bottom.

        Band [r0, r1) reads rows r0 - 1 .. r1 of [x, h] (zeros beyond the image, as the conv's
        padding); row r0 - 1 of h has by then been updated, so its value from before this step is
        kept aside when the band above is written.
        """
        B, _, height, width = h.shape
        n = self.hidden_channels
        starts = list(itertools.accumulate((p.shape[1] for p in pieces), initial=0))
        cx = starts[-1]      # a wrong total fails in the conv, as on the training path
        rows = band_rows(height, width)
        above = None                                   # h of row r0 - 1 before this step
        for r0 in range(0, height, rows):
            r1 = min(r0 + rows, height)
            lo, hi = max(r0 - 1, 0), min(r1 + 1, height)
            window = pieces[0].new_zeros((B, cx + n, r1 - r0 + 2, width))
            rows_in = slice(lo - r0 + 1, hi - r0 + 1)
            for start, piece in zip(starts, pieces):
                window[:, start:start + piece.shape[1], rows_in] = piece[:, :, lo:hi]
            window[:, cx:, rows_in] = h[:, :, lo:hi]
            if above is not None:
                window[:, cx:, 0] = above
            gates = F.conv2d(window, self.conv.weight, self.conv.bias, padding=(0, 1)).float()
            del window
            above = h[:, :, r1 - 1].clone()
            gates[:, :3 * n].sigmoid_()
            gates[:, 3 * n:].tanh_()
            i, f, o, g = gates.split(n, dim=1)
            c_band = c[:, :, r0:r1].mul_(f).addcmul_(i, g)
            h[:, :, r0:r1].copy_(c_band).tanh_().mul_(o)
            del gates, i, f, o, g, c_band    # before the next band allocates its own
        return h, c


def is_channels_last(x: torch.Tensor) -> bool:
    """True for a 4-D tensor stored channels-last (and not also plain contiguous)."""
    return x.ndim == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last)


def zero_state(like: torch.Tensor, channels: int, height: int, width: int) -> LSTMState:
    """Zero (h, c), each (B, channels, height, width) float32, on ``like``'s device and in its
    layout (channels-last or contiguous); B from ``like`` (B, ., ., .)."""
    layout = torch.channels_last if is_channels_last(like) else torch.contiguous_format

    def zeros():
        return torch.zeros((like.shape[0], channels, height, width), dtype=torch.float32,
                           device=like.device).contiguous(memory_format=layout)
    return zeros(), zeros()


def band_rows(height: int, width: int) -> int:
    """Rows per band of ``ConvLSTMCell``'s inference step: an eighth of the image, but at least
    ``MIN_BAND_PIXELS`` pixels (smaller bands would cost more in per-call overhead than they
    save)."""
    return min(height, max(-(-height // BANDS), -(-MIN_BAND_PIXELS // width)))


class CostSkip(nn.Module):
    """``scale * mean_c(cost)``: a plane-sweep score added to the logit (scale learnable, init 1).

    The cost fed to HU-LSTM is the negated variance (higher = better match), so at initialisation
    the arg-max over depth of this term is a plane sweep on the DRENet features.
    """

    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, cost: torch.Tensor) -> torch.Tensor:
        return self.scale * cost.mean(dim=1)


class HULSTM(nn.Module):
    """The recurrent regulariser. ``step(cost (B, C, H, W), states) -> (logit (B, H, W), states)``."""

    def __init__(self, cost_channels: int, config: RegularizerConfig):
        super().__init__()
        h0, h1, h2, h3, h4 = config.hidden_channels
        self.cells = nn.ModuleList([
            ConvLSTMCell(cost_channels, h0),
            ConvLSTMCell(h0, h1),
            ConvLSTMCell(h1, h2),
            ConvLSTMCell(h2 + h1, h3),
            ConvLSTMCell(h3 + h0, h4),
        ])
        self.up_quarter = UpConvGnRelu(h2, h2)
        self.up_half = UpConvGnRelu(h3, h3)
        self.to_logit = nn.Conv2d(h4, 1, 3, padding=1)
        self.cost_skip = CostSkip() if config.cost_skip else None

    def step(self, cost: torch.Tensor, states: list[LSTMState | None] | None = None
             ) -> tuple[torch.Tensor, list[LSTMState]]:
        """One depth step. ``states`` is None at the first step; returns (logit (B, H, W), states)."""
        states = states or [None] * 5
        s0 = self.cells[0](cost, states[0])
        s1 = self.cells[1](F.max_pool2d(s0[0], 2), states[1])
        s2 = self.cells[2](F.max_pool2d(s1[0], 2), states[2])
        s3 = self.cells[3]((self.up_quarter(s2[0]), s1[0]), states[3])
        s4 = self.cells[4]((self.up_half(s3[0]), s0[0]), states[4])
        with torch.autocast(cost.device.type, enabled=False):
            logit = self.to_logit(s4[0].float())[:, 0]
        if self.cost_skip is not None:
            logit = logit + self.cost_skip(cost.float())
        return logit, [s0, s1, s2, s3, s4]

    def initial_states(self, cost: torch.Tensor) -> list[LSTMState]:
        """The zero state of all five cells for a cost map (B, C, H, W) (what ``step`` starts
        from when given None; passing it instead lets a compiled step see one signature)."""
        H, W = cost.shape[-2:]
        sizes = ((H, W), (H // 2, W // 2), (H // 4, W // 4), (H // 2, W // 2), (H, W))
        return [zero_state(cost, cell.hidden_channels, h, w) for cell, (h, w) in zip(self.cells, sizes)]
