"""Streaming winner-take-all over depth: constant memory in D, stable for any logits.

For logits l_0..l_{D-1} per pixel the accumulator keeps m = max_i l_i, s = sum_i exp(l_i - m) and
the value at the arg-max. The winner's softmax probability is exp(l_win - m) / s = 1 / s.

With ``radius`` r > 0 the probability reported is the softmax mass of the winner and the r
hypotheses on each side of it, sum_{|i - win| <= r} exp(l_i - m) / s (MVSNet's confidence sums
the probability around the winner the same way). It needs the last r logits (a ring buffer, so
memory is O(r), not O(D)) for the hypotheses before a new winner, and adds the r after it as
they come.
"""

from __future__ import annotations

import torch


class StreamingArgmax:
    """Accumulates ``update(logit (B, H, W), value (B,) or (B, H, W))`` over depth steps."""

    def __init__(self, radius: int = 0):
        if radius < 0:
            raise ValueError(f"StreamingArgmax: radius must be >= 0, got {radius}")
        self.radius = radius
        self.running_max: torch.Tensor | None = None
        self.sum_exp: torch.Tensor | None = None
        self.near_exp: torch.Tensor | None = None    # sum of exp(l_i - m) within the radius
        self.recent: torch.Tensor | None = None      # (radius, B, H, W) ring of the last logits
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
            if self.radius:
                self.near_exp = torch.ones_like(logit)
                self.recent = torch.full((self.radius, *logit.shape), -torch.inf,
                                         dtype=logit.dtype, device=logit.device)
        else:
            new_max = torch.maximum(self.running_max, logit)
            self.sum_exp = self.sum_exp * torch.exp(self.running_max - new_max) + torch.exp(logit - new_max)
            better = logit > self.running_max
            if self.radius:
                # a new winner: itself plus the ring (the r steps before it); else add this
                # step when it lies within r after the winner (m is then unchanged)
                before = torch.exp(self.recent - logit).sum(dim=0).add_(1.0)
                after = (self.steps - self.best_index <= self.radius).to(logit.dtype)
                self.near_exp = torch.where(
                    better, before, self.near_exp + after * torch.exp(logit - self.running_max))
            self.best_value = torch.where(better, value, self.best_value)
            self.best_index = torch.where(better, torch.full_like(self.best_index, self.steps),
                                          self.best_index)
            self.running_max = new_max
        if self.radius:
            self.recent[self.steps % self.radius] = logit
        self.steps += 1

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(value at the arg-max (B, H, W), its softmax probability, or the mass within the
        radius (B, H, W))."""
        if self.running_max is None:
            raise RuntimeError("StreamingArgmax.result() called before any update()")
        if self.radius:
            return self.best_value, (self.near_exp / self.sum_exp).clamp_(max=1.0)
        return self.best_value, 1.0 / self.sum_exp
