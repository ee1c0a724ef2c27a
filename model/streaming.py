"""Streaming winner-take-all over depth: constant memory in D, stable for any logits.

For logits l_0..l_{D-1} per pixel the accumulator keeps m = max_i l_i, s = sum_i exp(l_i - m) and
the value at the arg-max. The winner's softmax probability is exp(l_win - m) / s = 1 / s.

With ``radius`` r > 0 the probability reported is the softmax mass of the winner and the r
hypotheses on each side of it, sum_{|i - win| <= r} exp(l_i - m) / s (MVSNet's confidence sums
the probability around the winner the same way). With ``local_mean`` the value reported is the
probability-weighted mean of the values in that window (a sub-hypothesis refinement of the
winner). Both need the last r logits (and values), kept in a ring buffer, for the hypotheses
before a new winner, and add the r after it as they come: memory is O(r), not O(D).

``ParabolaRefiner`` is the other sub-hypothesis refinement: the vertex of the parabola through
the scores (logits) at the winner and its two neighbours, with O(1) memory in D.
"""

from __future__ import annotations

import torch


class StreamingArgmax:
    """Accumulates ``update(logit (B, H, W), value (B,) or (B, H, W))`` over depth steps."""

    def __init__(self, radius: int = 0, local_mean: bool = False):
        if radius < 0:
            raise ValueError(f"StreamingArgmax: radius must be >= 0, got {radius}")
        if local_mean and radius == 0:
            raise ValueError("StreamingArgmax: local_mean needs a radius >= 1")
        self.radius, self.local_mean = radius, local_mean
        self.running_max: torch.Tensor | None = None
        self.sum_exp: torch.Tensor | None = None
        self.near_exp: torch.Tensor | None = None     # sum of exp(l_i - m) within the radius
        self.near_value: torch.Tensor | None = None   # sum of exp(l_i - m) v_i within the radius
        self.recent: torch.Tensor | None = None       # (radius, B, H, W) ring of the last logits
        self.recent_values: torch.Tensor | None = None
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
            if self.local_mean:
                self.near_value = value.clone()
                self.recent_values = torch.zeros_like(self.recent)
        else:
            new_max = torch.maximum(self.running_max, logit)
            self.sum_exp = self.sum_exp * torch.exp(self.running_max - new_max) + torch.exp(logit - new_max)
            better = logit > self.running_max
            if self.radius:
                # a new winner: itself plus the ring (the r steps before it); else add this
                # step when it lies within r after the winner (m is then unchanged)
                weights = torch.exp(self.recent - logit)
                after = (self.steps - self.best_index <= self.radius).to(logit.dtype) \
                    * torch.exp(logit - self.running_max)
                self.near_exp = torch.where(better, weights.sum(dim=0).add_(1.0),
                                            self.near_exp + after)
                if self.local_mean:
                    before = (weights * self.recent_values).sum(dim=0).add_(value)
                    self.near_value = torch.where(better, before, self.near_value + after * value)
            self.best_value = torch.where(better, value, self.best_value)
            self.best_index = torch.where(better, torch.full_like(self.best_index, self.steps),
                                          self.best_index)
            self.running_max = new_max
        if self.radius:
            self.recent[self.steps % self.radius] = logit
        if self.local_mean:
            self.recent_values[self.steps % self.radius] = value
        self.steps += 1

    def result(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(the value at the arg-max, or the local mean; the winner's softmax probability, or
        the mass within the radius), each (B, H, W)."""
        if self.running_max is None:
            raise RuntimeError("StreamingArgmax.result() called before any update()")
        value = self.near_value / self.near_exp if self.local_mean else self.best_value
        if self.radius:
            return value, (self.near_exp / self.sum_exp).clamp_(max=1.0)
        return value, 1.0 / self.sum_exp


class ParabolaRefiner:
    """Sub-hypothesis depth from the parabola through the scores at the winner and its two
    neighbours; tracks those three scores along the sweep (memory O(1) in D).

    Any score whose arg-max is the winner works: ZNCC for the plane sweep, logits (log-
    probabilities up to a constant) for the network.
    """

    def __init__(self):
        self.prev = self.left = self.centre = self.right = None

    def update(self, score: torch.Tensor, best_index: torch.Tensor, step: int) -> None:
        """After ``StreamingArgmax.update`` of step ``step`` with this ``score`` (B, H, W)."""
        if self.prev is None:
            self.left, self.centre = torch.full_like(score, float("nan")), score
            self.right = torch.full_like(score, float("nan"))
        else:   # the step after the winner is its right neighbour; a new winner has none yet
            new_best = best_index == step
            self.right = torch.where(best_index == step - 1, score, self.right).masked_fill_(
                new_best, float("nan"))
            self.left = torch.where(new_best, self.prev, self.left)
            self.centre = torch.where(new_best, score, self.centre)
        self.prev = score

    def refine(self, best_index: torch.Tensor, depth_hypotheses: torch.Tensor) -> torch.Tensor:
        """Depth (B, H, W) at the vertex of the parabola, within half a step of the winner;
        the winner's own depth where a neighbour is missing (first or last hypothesis).
        ``depth_hypotheses``: (B, D) planes, or (B, D, H, W) depths per pixel."""
        curvature = self.left - 2 * self.centre + self.right
        ok = torch.isfinite(curvature) & (curvature < 0)
        safe = torch.where(ok, curvature, torch.full_like(curvature, -1.0))
        offset = torch.where(ok, (self.left - self.right) / (2 * safe),
                             torch.zeros_like(curvature)).clamp(-0.5, 0.5)
        B, D = depth_hypotheses.shape[:2]
        hyp = depth_hypotheses.to(offset.dtype).reshape(B, D, -1)   # (B, D, 1) or (B, D, H W)

        def at(index):
            index = index.clamp(0, D - 1).reshape(B, 1, -1)
            return hyp.expand(-1, -1, index.shape[-1]).gather(1, index).view_as(offset)

        centre = at(best_index)
        toward = torch.where(offset >= 0, at(best_index + 1), at(best_index - 1))
        return centre + offset.abs() * (toward - centre)
