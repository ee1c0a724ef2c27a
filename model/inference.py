"""Streaming depth inference: the per-depth step of DH-RMVSNet without holding the volume.

``SweepEngine`` runs the sweep of one network on one device, as fast as that device allows:
- convolutions in reduced precision under autocast (``model.precision``), the accuracy-critical
  parts in float32 (the modules' ``Precision:`` notes);
- weights, features and recurrent state channels-last, with no layout change inside a step;
- DRENet, the depth step and the running arg-max compiled by ``torch.compile`` (inductor): it
  fuses the four-tap gathers of all source views, the cost, the GroupNorms and the LSTM gate
  arithmetic into a few loops between the convolutions. Compiling happens once per image size
  and process (inductor's on-disk cache makes later processes quick). Where compiling is
  unavailable or fails, the engine says so in the log and runs the same step eagerly.
The same engine gives the training forward (``SweepEngine.logits``). ``estimate_depth`` is the
plain path: float32, eager (the reference the fast path is measured and tested against).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from model.narrow import NarrowSampling, halve_views, inverse_depth_step, upsample_depth
from model.network import DHRMVSNet
from model.precision import resolve_precision
from model.streaming import ParabolaRefiner, StreamingArgmax
from model.warping import MIN_GATHER_BORDER

log = logging.getLogger(__name__)

REFINEMENTS = ("none", "local_mean", "parabola")
"""How the sweep reports depth below the hypothesis spacing (see ``estimate_depth``)."""


class _Recompute(Exception):
    """Raised by ``SweepEngine._run`` after a compile failure turned the engine eager."""


@dataclass(frozen=True)
class DepthEstimate:
    """Winner-take-all depth (B, H, W) and the winner's softmax probability (B, H, W)."""

    depth: torch.Tensor
    prob: torch.Tensor


class SweepEngine:
    """The depth sweep of ``net`` at a ``precision`` (``model.precision.PRECISIONS``), compiled
    when ``compile``: ``estimate`` streams for inference, ``logits`` is the training forward.

    Compiled, these graphs run: DRENet (once per view), the bilinear taps of a depth (a graph of
    their own: fused into the gather, inductor recomputes their index arithmetic for every block
    of channels, 24 ms against 11 ms at 384x288), the depth step, and the running arg-max and
    refinement (inference). The compiled path is channels-last: the engine converts ``net``'s
    weights in place (their values stay the same). ``auto`` precision means reduced precision
    only when compiled: run eagerly, bf16 is slower than float32 on a CPU (GroupNorms and gate
    arithmetic are not fused). If compiling fails, the engine logs why and goes on eagerly
    (contiguous, and float32 for ``auto``).
    """

    def __init__(self, net: DHRMVSNet, precision: str = "fp32", compile: bool = False):
        self.net, self.precision = net, precision
        self._compiled = None
        if compile:
            # Each engine's graphs are guarded per image size, plane or per-pixel depths and
            # first or later step; dynamo counts the variants of a function over all engines
            # of the process (coarse and narrow passes, several sizes): allow them all.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
            static = dict(dynamic=False)
            self._compiled = {"features": torch.compile(self._autocast_features, **static),
                              "taps": torch.compile(_bilinear_taps, **static),
                              "step": torch.compile(self._autocast_step, **static),
                              # its step counters are ints: dynamic after the first change
                              "track": torch.compile(_track)}
        self._configure()

    @property
    def compiled(self) -> bool:
        return self._compiled is not None

    def _configure(self) -> None:
        device = next(self.net.parameters()).device
        eager_auto = self.precision == "auto" and not self.compiled
        self.dtype = resolve_precision("fp32" if eager_auto else self.precision, device)
        if self.compiled:
            self.net.to(memory_format=torch.channels_last)

    def _autocast(self, device: torch.device):
        return torch.autocast(device.type, dtype=self.dtype, enabled=self.dtype != torch.float32)

    def _autocast_features(self, images):
        with self._autocast(images.device):
            return self.net.features(images)

    def _autocast_step(self, context, depth, states, taps=None):
        with self._autocast(depth.device):
            return self.net.step(context, depth, states, taps)

    def _run(self, part: str, *args):
        """The compiled ``part``; on a compile failure the engine turns eager and the view is
        started again (``_Recompute``)."""
        try:
            return self._compiled[part](*args)
        except Exception as exc:   # no C++ compiler, unsupported platform, inductor bug
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            log.warning("torch.compile of the network failed (%s: %s); running it eagerly",
                        type(exc).__name__, first_line)
            self._compiled = None
            self._configure()
            self.net.to(memory_format=torch.contiguous_format)
            raise _Recompute from exc

    def prepare(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor):
        """``DHRMVSNet.prepare`` (features of all views) at the engine's precision and layout."""
        if self.compiled:
            return self.net.prepare(images, K, cam_from_world, source_border=MIN_GATHER_BORDER,
                                    extract=lambda x: self._run("features", x))
        with self._autocast(images.device):
            return self.net.prepare(images, K, cam_from_world)

    def step(self, context, depth: torch.Tensor, states):
        """One depth step (``DHRMVSNet.step``), compiled unless compiling failed before."""
        if self.compiled:
            return self._run("step", context, depth, states, self._run("taps", context.warper, depth))
        return self._autocast_step(context, depth, states)

    def track(self, winner: StreamingArgmax, refiner: ParabolaRefiner | None, logit: torch.Tensor,
              depth: torch.Tensor, step: int) -> None:
        """Feed one step's logit to the running arg-max (and the refiner)."""
        if self.compiled:
            self._run("track", winner, refiner, logit, depth, step)
        else:
            _track(winner, refiner, logit, depth, step)

    def logits(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
               depth_hypotheses: torch.Tensor) -> torch.Tensor:
        """The training forward: logits (B, D, H, W) float32 over the ascending
        ``depth_hypotheses`` (B, D), with autograd (``DHRMVSNet.forward``, compiled or not)."""
        if not self.compiled:
            with self._autocast(images.device):
                return self.net(images, K, cam_from_world, depth_hypotheses)
        try:
            context = self.prepare(images, K, cam_from_world)
            states, logits = self.net.initial_states(context), []
            for i in range(depth_hypotheses.shape[1]):
                logit, states = self.step(context, depth_hypotheses[:, i], states)
                logits.append(logit)
            return torch.stack(logits, dim=1)
        except _Recompute:
            return self.logits(images, K, cam_from_world, depth_hypotheses)

    @torch.inference_mode()
    def estimate(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                 depth_hypotheses: torch.Tensor, prob_radius: int = 0, refinement: str = "none"
                 ) -> DepthEstimate:
        """Step through ``depth_hypotheses`` keeping only LSTM state and a running arg-max:
        (B, D) fronto-parallel planes, or (B, D, H, W) depths per pixel (the narrow pass).

        Peak memory is independent of D. Inputs as ``DHRMVSNet.forward``. ``prob_radius`` r: the
        probability is the softmax mass of the winner and the r hypotheses on each side of it
        (0: the winner's own, the paper's). ``refinement``: ``none`` reports the winner's depth;
        ``local_mean`` the probability-weighted mean depth of those 2r + 1 hypotheses;
        ``parabola`` the vertex of the parabola through the logits at the winner and its two
        neighbours (``model.streaming``). Depth and probability are float32.
        """
        if refinement not in REFINEMENTS:
            raise ValueError(f"refinement must be one of {REFINEMENTS}, got {refinement!r}")
        try:
            return self._estimate(images, K, cam_from_world, depth_hypotheses, prob_radius,
                                  refinement)
        except _Recompute:   # compiling failed: the engine is now eager, start the view again
            return self._estimate(images, K, cam_from_world, depth_hypotheses, prob_radius,
                                  refinement)

    def warm_up(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                planes: torch.Tensor, prob_radius: int = 0, refinement: str = "none") -> None:
        """Compile the graphs for these shapes on a short sweep through ``planes`` (B, 3):
        the tracking graph is specialised for steps 0 and 1, and from step 2 on made dynamic."""
        self.estimate(images, K, cam_from_world, planes, prob_radius, refinement)

    def _estimate(self, images, K, cam_from_world, depth_hypotheses, prob_radius, refinement):
        context = self.prepare(images, K, cam_from_world)
        states = self.net.initial_states(context)
        winner = StreamingArgmax(prob_radius, refinement == "local_mean")
        refiner = ParabolaRefiner() if refinement == "parabola" else None
        for i in range(depth_hypotheses.shape[1]):
            # fresh strides: a slice's batch stride depends on D, and the compiled step's
            # guards on it would recompile for every D (the warm-up's 3 planes included)
            depth = depth_hypotheses[:, i].clone(memory_format=torch.contiguous_format)
            logit, states = self.step(context, depth, states)
            self.track(winner, refiner, logit, depth, i)
        depth, prob = winner.result()
        if refiner is not None:
            depth = refiner.refine(winner.best_index, depth_hypotheses).to(depth.dtype)
        return DepthEstimate(depth=depth, prob=prob)


class CoarseToFineEngine:
    """Two passes (beyond the paper): the full recurrent sweep on the views halved ``levels``
    times, then a narrow pass at the input size through ``narrow.num_hypotheses`` depths per
    pixel around the upsampled coarse depth, by its own network (``fine``; trained for that
    spacing). At 768x576 with one level, the coarse sweep runs at 384x288, the size the network
    is trained at, and each of its steps costs a quarter of a full-size one.

    The depth is the narrow pass's (parabola-refined when ``refinement`` is parabola); the
    probability is the coarse sweep's, upsampled: it says how sure the whole sweep was, where
    the narrow pass's softmax only ranks its few close depths.
    """

    def __init__(self, coarse: SweepEngine, fine: SweepEngine, narrow: NarrowSampling,
                 levels: int = 1):
        if levels < 1:
            raise ValueError(f"CoarseToFineEngine: levels must be >= 1, got {levels}")
        self.coarse, self.fine, self.narrow, self.levels = coarse, fine, narrow, levels

    @property
    def compiled(self) -> bool:
        return self.coarse.compiled and self.fine.compiled

    @property
    def dtype(self) -> torch.dtype:
        return self.coarse.dtype

    def coarse_views(self, images: torch.Tensor, K: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """The views the coarse sweep sees: ``halve_views`` applied ``levels`` times."""
        for _ in range(self.levels):
            images, K = halve_views(images, K)
        return images, K

    def estimate(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                 depth_hypotheses: torch.Tensor, prob_radius: int = 0, refinement: str = "none"
                 ) -> DepthEstimate:
        """Inputs as ``SweepEngine.estimate``, with ``depth_hypotheses`` (B, D) the coarse
        sweep's planes; H and W multiples of 4 (the coarse sweep sees the views padded to
        multiples of 4 * 2**levels). Depth and probability (B, H, W)."""
        return self._estimate(images, K, cam_from_world, depth_hypotheses, prob_radius,
                              refinement)

    def warm_up(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                planes: torch.Tensor, prob_radius: int = 0, refinement: str = "none") -> None:
        """Compile both passes' graphs for these shapes: ``planes`` (B, 3) for the coarse sweep,
        then the first three of the narrow depths (the narrow pass's graphs are per depth step,
        so its other depths would add compute, not graphs)."""
        self._estimate(images, K, cam_from_world, planes, prob_radius, refinement,
                       narrow_depths=planes.shape[1])

    def _estimate(self, images, K, cam_from_world, depth_hypotheses, prob_radius, refinement,
                  narrow_depths: int | None = None) -> DepthEstimate:
        H, W = images.shape[-2:]
        small, small_K = self.coarse_views(pad_to_multiple(images, 4 * 2 ** self.levels), K)
        coarse = self.coarse.estimate(small, small_K, cam_from_world, depth_hypotheses,
                                      prob_radius, refinement)
        Hp, Wp = small.shape[-2] * 2 ** self.levels, small.shape[-1] * 2 ** self.levels
        centre = upsample_depth(coarse.depth.float(), Hp, Wp)[:, :H, :W]
        narrow = self.narrow.hypotheses(centre, inverse_depth_step(depth_hypotheses))
        fine = self.fine.estimate(images, K, cam_from_world, narrow[:, :narrow_depths], 0,
                                  "parabola" if refinement == "parabola" else "none")
        prob = torch.nn.functional.interpolate(coarse.prob[:, None].float(), size=(Hp, Wp),
                                               mode="bilinear", align_corners=False)[:, 0, :H, :W]
        return DepthEstimate(depth=fine.depth, prob=prob.contiguous())


def pad_to_multiple(images: torch.Tensor, multiple: int) -> torch.Tensor:
    """Images (..., H, W) padded at the bottom and right, by repeating the last row and column,
    to multiples of ``multiple`` (the coarse sweep halves them; K is unchanged by such padding)."""
    H, W = images.shape[-2:]
    pad_h, pad_w = -H % multiple, -W % multiple
    if not (pad_h or pad_w):
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    padded = torch.nn.functional.pad(flat, (0, pad_w, 0, pad_h), mode="replicate")
    return padded.view(*images.shape[:-2], H + pad_h, W + pad_w)


def _bilinear_taps(warper, depth):
    return warper.bilinear_taps(depth)


def _track(winner, refiner, logit, depth, step):
    winner.update(logit, depth)
    if refiner is not None:
        refiner.update(logit.float(), winner.best_index, step)


def estimate_depth(net: DHRMVSNet, images: torch.Tensor, K: torch.Tensor,
                   cam_from_world: torch.Tensor, depth_hypotheses: torch.Tensor,
                   prob_radius: int = 0, refinement: str = "none") -> DepthEstimate:
    """``SweepEngine.estimate`` in float32, eagerly (the reference path)."""
    return SweepEngine(net).estimate(images, K, cam_from_world, depth_hypotheses, prob_radius,
                                     refinement)
