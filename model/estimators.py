"""Depth estimators: what runs per view, behind one interface, chosen by name.

Every estimator takes a reference view with its sources and the planes of its depth range:
images (B, V, 3, H, W) in [0, 1] with view 0 the reference, K (B, V, 3, 3), cam_from_world
(B, V, 4, 4) and depth_hypotheses (B, D) ascending; it returns a ``DepthEstimate``: depth and
probability (B, H, W), float32. ``warm_up`` compiles whatever the estimator compiles for these
shapes on a short sweep (B, 3), so that the first real view compiles nothing.

- ``SweepEngine`` (``model.inference``): the network's single sweep at the input size;
- ``CoarseToFineEngine`` (``model.inference``): the network's two passes;
- ``PlaneSweep`` (here): the classical ZNCC plane sweep (``model.planesweep``).

``ESTIMATORS`` names the families a config may choose (``model.estimator``). A family is built
once per process, ``Family.build(config, load_weights)``, from the run's model config (read by
attribute: ``precision``, ``compile``, ``coarse_to_fine``, ``planesweep``) and a
``load_weights(which)`` callable (which: "network" or "narrow") that the caller gives, so this
package opens no checkpoint file itself. ``for_levels(k)`` then gives the estimator for views
halved ``k`` times before the sweep (0: a single sweep at the input size; coarse-to-fine
otherwise). A new estimator is one family class and one line in ``ESTIMATORS``.
"""

from __future__ import annotations

from typing import Protocol

import torch

from model.inference import CoarseToFineEngine, DepthEstimate, SweepEngine
from model.narrow import NarrowSampling
from model.planesweep import PlaneSweepConfig, plane_sweep_depth


class DepthEstimator(Protocol):
    """One view's depth from its images and planes (the module docstring gives the shapes)."""

    @property
    def compiled(self) -> bool: ...

    @property
    def dtype(self) -> torch.dtype: ...

    def estimate(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                 depth_hypotheses: torch.Tensor, prob_radius: int = 0,
                 refinement: str = "none") -> DepthEstimate: ...

    def warm_up(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                planes: torch.Tensor, prob_radius: int = 0, refinement: str = "none") -> None: ...


class PlaneSweep:
    """The classical plane sweep as an estimator: no weights, nothing compiled. Its confidence
    is the probability; ``prob_radius`` and ``refinement`` are its config's
    (``PlaneSweepConfig``), not the call's."""

    compiled = False
    dtype = torch.float32

    def __init__(self, config: PlaneSweepConfig = PlaneSweepConfig()):
        self.config = config

    def estimate(self, images, K, cam_from_world, depth_hypotheses, prob_radius=0,
                 refinement="none") -> DepthEstimate:
        return plane_sweep_depth(images, K, cam_from_world, depth_hypotheses, self.config)

    def warm_up(self, images, K, cam_from_world, planes, prob_radius=0, refinement="none"):
        """Nothing to compile."""


class NetworkFamily:
    """The network's sweeps, loaded once: ``for_levels(0)`` the single sweep at the input size
    (``net``), ``for_levels(k)`` the coarse sweep on views halved k times then the narrow pass
    (``load_narrow()`` gives its network, loaded on first use and shared by every k)."""

    @classmethod
    def build(cls, config, load_weights) -> "NetworkFamily":
        return cls(load_weights("network"), config.precision, config.compile,
                   config.coarse_to_fine, lambda: load_weights("narrow"))

    def __init__(self, net, precision: str, compile: bool, narrow: NarrowSampling,
                 load_narrow):
        self.single = SweepEngine(net, precision, compile)
        self._precision, self._compile = precision, compile
        self._narrow, self._load_narrow = narrow, load_narrow
        self._fine: SweepEngine | None = None
        self._two_pass: dict[int, CoarseToFineEngine] = {}

    def for_levels(self, levels: int) -> DepthEstimator:
        if not levels:
            return self.single
        if levels not in self._two_pass:
            if self._fine is None:
                self._fine = SweepEngine(self._load_narrow(), self._precision, self._compile)
            self._two_pass[levels] = CoarseToFineEngine(self.single, self._fine, self._narrow,
                                                        levels)
        return self._two_pass[levels]


class PlaneSweepFamily:
    """The plane sweep at every level (it never runs coarse-to-fine)."""

    @classmethod
    def build(cls, config, load_weights) -> "PlaneSweepFamily":
        return cls(config.planesweep)

    def __init__(self, config: PlaneSweepConfig):
        self.single = PlaneSweep(config)

    def for_levels(self, levels: int) -> DepthEstimator:
        return self.single


ESTIMATORS: dict[str, type] = {"network": NetworkFamily, "planesweep": PlaneSweepFamily}
"""``model.estimator`` -> the family of estimators it means."""
