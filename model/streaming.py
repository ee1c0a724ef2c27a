"""Streaming winner-take-all over depth: constant memory in D, stable for any logits.

For logits l_0..l_{D-1} per pixel the accumulator keeps m = max_i l_i, s = sum_i exp(l_i - m) and
the value at the arg-max. The winner's softmax probability is exp(l_win - m) / s = 1 / s.
"""

from __future__ import annotations

import torch


class StreamingArgmax:
    """Accumulates ``update(logit (B, H, W), value (B,) or (B, H, W))`` over depth steps."""

    def __init__(self):
        self.running_max: torch.Tensor | None = None
        self.sum_exp: torch.Tensor | None = None
        self.best_value: torch.Tensor | None = None
        self.best_index: torch.Tensor | None = None
        self.steps = 0

    def update(self, logit: torch.Tensor, value: torch.Tensor) -> None:
        logit = logit.float()
        value = value.to(logit.dtype)
        value = value.view(-1, 1, 1).expand_as(logit) if value.ndim == 1 else value
        if self.running_max is None:
            self.running_max = logit.clone()
            self.sum_exp = torch.ones_like(logit)
            self.best_value = value.clone()
            self.best_index = torch.zeros_like(logit, dtype=torch.long)
        else:
            new_max = torch.maximum(self.running_max, logit)
            self.sum_exp = self.sum_exp * torch.exp(self.running_max - new_max) + torch.exp(logit - new_max)
            better = logit > self.running_max
            self.best_value = torch.where(better, value, self.best_value)
            self.best_index = torch.where(better, torch.full_like(self.best_index, self.steps),
                                          self.best_index)
            self.running_max = new_max
        self.steps += 1

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(value at the arg-max (B, H, W), its softmax probability (B, H, W))."""
        if self.running_max is None:
            raise RuntimeError("StreamingArgmax.result() called before any update()")
        return self.best_value, 1.0 / self.sum_exp
