"""HU-LSTM: a 2D U-Net whose every layer is a ConvLSTM cell, stepped along the depth axis (§4.2).

Per depth step i it maps a cost map (B, C, H, W) to a logit (B, 1, H, W), carrying (h, c) of the
five cells between steps:

    cell0 (H) -> maxpool -> cell1 (H/2) -> maxpool -> cell2 (H/4) -> up x2 -> [., h1] -> cell3 (H/2)
    -> up x2 -> [., h0] -> cell4 (H) -> 3x3 conv -> logit

Recurrent state is sized from the input at the first step, so H and W need only be multiples of 4.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.config import RegularizerConfig
from model.layers import UpConvGnRelu

LSTMState = tuple[torch.Tensor, torch.Tensor]


class ConvLSTMCell(nn.Module):
    """ConvLSTM cell; one 3x3 conv over [x, h] gives the gates in the order i, f, o, g.

    ``forward(x (B, Cin, H, W), state ((B, Ch, H, W), (B, Ch, H, W)) or None) -> (h, c)``;
    c = f * c_prev + i * g, h = o * tanh(c). Without autograd (inference) the state tensors are
    updated in place and returned, so stepping allocates no new state.
    """

    def __init__(self, in_channels: int, hidden_channels: int):
        super().__init__()
        self.hidden_channels = hidden_channels
        self.conv = nn.Conv2d(in_channels + hidden_channels, 4 * hidden_channels, 3, padding=1)

    def forward(self, x: torch.Tensor, state: LSTMState | None) -> LSTMState:
        if state is None:
            shape = (x.shape[0], self.hidden_channels, x.shape[2], x.shape[3])
            state = (x.new_zeros(shape), x.new_zeros(shape))
        h_prev, c_prev = state
        gates = self.conv(torch.cat([x, h_prev], dim=1))
        n = self.hidden_channels
        if torch.is_grad_enabled():
            i, f, o = torch.sigmoid(gates[:, :3 * n]).split(n, dim=1)
            g = torch.tanh(gates[:, 3 * n:])
            c = torch.addcmul(f * c_prev, i, g)
            return o * torch.tanh(c), c
        # Inference: the same arithmetic in place (gates, then the state itself).
        gates[:, :3 * n].sigmoid_()
        gates[:, 3 * n:].tanh_()
        i, f, o, g = gates.split(n, dim=1)
        c = c_prev.mul_(f).addcmul_(i, g)
        h = torch.tanh(c, out=h_prev).mul_(o)
        return h, c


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
        s3 = self.cells[3](torch.cat([self.up_quarter(s2[0]), s1[0]], dim=1), states[3])
        s4 = self.cells[4](torch.cat([self.up_half(s3[0]), s0[0]], dim=1), states[4])
        logit = self.to_logit(s4[0])[:, 0]
        if self.cost_skip is not None:
            logit = logit + self.cost_skip(cost)
        return logit, [s0, s1, s2, s3, s4]
