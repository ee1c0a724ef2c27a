"""A start-up estimate of what inferring one view costs at the run's image size: seconds and
peak tensor memory, measured on this machine and device in about a second.

The configured estimator runs eagerly (compiling takes up to a minute) on synthetic views
(random images, cameras a small baseline apart; ``1 + sources`` views of the run) at two small
sizes, with the torch threads a task of the run gets here:

- memory: prepare and one depth step at ``MEMORY_PROBE_PX`` under ``pipeline.tensor_memory``
  (live tensors on CPU, allocator statistics on CUDA); it also warms the kernels up. Every
  tensor of a view scales with its pixels (memory does not grow with D), so
  ``peak(W, H) = weights + bytes_per_px * W * H``. Above about 130,000 px HU-LSTM computes its
  gates in bands, which needs up to a fifth less: an upper bound at large sizes.
- time: at ``TIME_PROBE_PX`` (by device: a GPU is only busy at larger sizes), the part paid
  once per view (network: features of every view) and one depth step, so
  ``seconds(W, H, D) = (t_view + D * t_step) * (W * H) / (w * h)``. The network's compiled
  step (``model.compile``, the default) is ``COMPILED_SPEEDUP_CPU`` times faster on CPUs (5x
  with bf16, 1.1x in fp32); on CUDA its speed-up is not measured, and the estimate is the eager
  one.
Sizes are (width, height) in pixels; times are seconds of one task (one view at a time).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.config import ModelSection, RunConfig
from pipeline.scene import Scene
from pipeline.tensor_memory import peak_memory

MEMORY_PROBE_PX = (64, 48)
TIME_PROBE_PX = {"cpu": (128, 96), "cuda": (512, 384)}
COMPILED_SPEEDUP_CPU = {"bf16": 5.0, "fp32": 1.1}
"""Eager fp32 over compiled seconds per view on CPUs, by the precision ``auto`` resolves to:
with bf16 (AMX / AVX-512-bf16) 4.9x at 384x288 and 5.4x at 768x576 (``bench/speed.py``, README
"Fast inference"); compiled fp32 (an AVX2 CPU) about 1.1x (caliterra at 768x572, D=128, one
thread per worker on a 2-core AMD EPYC: eager estimate 413 s, compiled views 387-392 s after
each worker's first, 435-461 s with compiling)."""
_PROBE_DEPTH_RANGE = (2.0, 6.0)     # scene units, in front of every synthetic camera


@dataclass(frozen=True)
class ViewCost:
    """Estimated cost of inferring one view of ``width`` x ``height`` px against
    ``num_views - 1`` sources with ``num_depths`` hypotheses, on ``device`` with ``threads``
    torch threads: ``eager_s`` seconds eagerly, ``compiled_s`` compiled (None: not estimated),
    ``peak_bytes`` of tensors at most. ``probe`` is the (width, height) that was timed."""

    estimator: str
    width: int
    height: int
    num_views: int
    num_depths: int
    device: str
    threads: int
    probe: tuple[int, int]
    eager_s: float
    compiled_s: float | None
    peak_bytes: int
    coarse: tuple[int, int] | None = None
    """Coarse-to-fine: the (width, height) of the coarse sweep (its D = ``num_depths``), then
    ``narrow_depths`` per pixel at the full size; None: one sweep at the full size."""
    narrow_depths: int = 0


def measure_view_cost(model: ModelSection, width: int, height: int, num_views: int,
                      num_depths: int, threads: int) -> ViewCost:
    """``ViewCost`` of ``model``'s estimator at this size, measured here (about a second on a
    CPU core). ValueError when ``model.device`` is not available here."""
    from pipeline.inference import resolve_device

    device = resolve_device(model.device)
    memory_px = tuple(min(p, s) for p, s in zip(MEMORY_PROBE_PX, (width, height)))
    probe = tuple(min(p, s) for p, s in zip(TIME_PROBE_PX[device.type], (width, height)))
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.inference_mode():
            timer = (_NetworkProbe if model.estimator == "network" else _PlaneSweepProbe)(
                model, device)
            with peak_memory(device) as memory:
                timer.warm(_synthetic_views(num_views, *memory_px, device))
            t_view, t_step = timer.time(_synthetic_views(num_views, *probe, device))
    finally:
        torch.set_num_threads(previous)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    from pipeline.inference import coarse_levels, coarse_size

    full = width * height / (probe[0] * probe[1])
    levels = coarse_levels(model, width, height)
    coarse, narrow = None, 0
    if levels:     # the coarse sweep at its size, then features and the narrow steps at full size
        coarse, narrow = coarse_size(width, height, levels), model.coarse_to_fine.num_hypotheses
        small = coarse[0] * coarse[1] / (probe[0] * probe[1])
        eager_s = t_view * (small + full) + t_step * (num_depths * small + narrow * full)
    else:
        eager_s = (t_view + num_depths * t_step) * full
    compiled = model.estimator == "network" and model.compile and device.type == "cpu"
    speedup = COMPILED_SPEEDUP_CPU[compiled_precision(model.precision, device)]
    per_px = memory["peak_bytes"] / (memory_px[0] * memory_px[1])
    return ViewCost(model.estimator, width, height, num_views, num_depths, device.type, threads,
                    probe, eager_s, eager_s / speedup if compiled else None,
                    int((2 if levels else 1) * timer.weight_bytes + per_px * width * height),
                    coarse, narrow)


def compiled_precision(precision: str, device: torch.device) -> str:
    """``bf16`` or ``fp32``: what the compiled step of ``precision`` runs in on ``device``."""
    from model.precision import resolve_precision

    return "bf16" if resolve_precision(precision, device) == torch.bfloat16 else "fp32"


def _synthetic_views(num_views: int, width: int, height: int, device: torch.device):
    """(images (1, V, 3, H, W) in [0, 1], K (1, V, 3, 3), cam_from_world (1, V, 4, 4)): cameras
    looking down +z, 5% of the near depth apart along x."""
    generator = torch.Generator().manual_seed(0)
    images = torch.rand(1, num_views, 3, height, width, generator=generator)
    K = torch.tensor([[1.2 * width, 0.0, (width - 1) / 2], [0.0, 1.2 * width, (height - 1) / 2],
                      [0.0, 0.0, 1.0]]).expand(1, num_views, 3, 3).clone()
    cam_from_world = torch.eye(4).expand(1, num_views, 4, 4).clone()
    cam_from_world[0, :, 0, 3] = 0.05 * _PROBE_DEPTH_RANGE[0] * torch.arange(num_views)
    return images.to(device), K.to(device), cam_from_world.to(device)


def _clock(device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


class _NetworkProbe:
    """The configured network's eager sweep engine: ``warm`` prepares and takes one depth step;
    ``time`` gives (prepare seconds, seconds of one step: the faster of two after a first)."""

    def __init__(self, model: ModelSection, device: torch.device):
        from model.inference import SweepEngine
        from pipeline.checkpoints import load_model
        from pipeline.inference import checkpoint_path

        self.net, _ = load_model(checkpoint_path(model), device)
        self.engine = SweepEngine(self.net, model.precision, compile=False)
        self.weight_bytes = sum(p.numel() * p.element_size() for p in self.net.parameters())
        self.device = device
        self.depth = torch.tensor([_PROBE_DEPTH_RANGE[0]], device=device)

    def _sweep(self, views, steps: int) -> tuple[float, list[float]]:
        start = _clock(self.device)
        context = self.engine.prepare(*views)
        states = self.net.initial_states(context)
        prepared = _clock(self.device)
        times = []
        for _ in range(steps):
            begin = _clock(self.device)
            _, states = self.engine.step(context, self.depth, states)
            times.append(_clock(self.device) - begin)
        return prepared - start, times

    def warm(self, views) -> None:
        self._sweep(views, 1)

    def time(self, views) -> tuple[float, float]:
        t_view, steps = self._sweep(views, 3)
        return t_view, min(steps[1:])


class _PlaneSweepProbe:
    """The configured plane sweep: ``warm`` sweeps 2 depths; ``time`` gives (seconds outside the
    depth steps, seconds of one step) from sweeps of 2 and 10 depths."""

    weight_bytes = 0

    def __init__(self, model: ModelSection, device: torch.device):
        self.config, self.device = model.planesweep, device

    def _sweep(self, views, num_depths: int) -> float:
        from model.hypotheses import DepthSampling
        from model.planesweep import plane_sweep_depth

        ranges = [torch.tensor([r], dtype=torch.float64) for r in _PROBE_DEPTH_RANGE]
        hypotheses = DepthSampling(num_depths=num_depths).hypotheses(*ranges).float()
        start = _clock(self.device)
        plane_sweep_depth(*views, hypotheses.to(self.device), self.config)
        return _clock(self.device) - start

    def warm(self, views) -> None:
        self._sweep(views, 2)

    def time(self, views) -> tuple[float, float]:
        few, many = self._sweep(views, 2), self._sweep(views, 10)
        t_step = max(many - few, 0.0) / 8
        return max(few - 2 * t_step, 0.0), t_step


def typical_num_depths(scene: Scene, model: ModelSection) -> int:
    """D of a typical view: ``model.depth.num_depths``, or for "auto" the median over the views
    with a depth range of what it resolves to (``max_depths`` when none has one)."""
    from pipeline.inference import scene_view_sampling

    if not model.depth.is_auto:
        return int(model.depth.num_depths)
    counts = [scene_view_sampling(scene, i, model).num_depths for i, v in enumerate(scene.views)
              if v.depth_min is not None and v.depth_max is not None]
    return int(np.median(counts)) if counts else model.depth.max_depths


def scene_view_cost(config: RunConfig, scene: Scene) -> ViewCost:
    """``measure_view_cost`` for a typical view of ``scene`` (read with ``config.scene``) as
    ``config`` runs it: its size, sources and D, the torch threads a task gets here."""
    from pipeline.cluster_sizing import task_torch_threads
    from pipeline.inference import resolve_estimator

    model = resolve_estimator(config.model)
    width, height = scene.largest_view_size()
    neighbours = max((len(v.neighbors) for v in scene.views), default=0)
    sources = min(model.num_source_views, neighbours) or model.num_source_views
    return measure_view_cost(model, width, height, 1 + sources, typical_num_depths(scene, model),
                             task_torch_threads(config.cluster, model.torch_threads))


def describe_view_cost(cost: ViewCost) -> str:
    """One line, e.g. "estimate: about 79 s per view (network compiled, ~5x the eager 395 s), at
    most 0.71 GB of tensors, at 768x576, D=128, 5 views, on cpu with 1 torch thread (eager steps
    timed at 128x96 and scaled)"."""
    if cost.compiled_s is None:
        speed = f"about {_seconds(cost.eager_s)} per view ({cost.estimator}, eager)"
    else:
        speed = (f"about {_seconds(cost.compiled_s)} per view ({cost.estimator} compiled, "
                 f"~{cost.eager_s / cost.compiled_s:.2g}x the eager {_seconds(cost.eager_s)})")
    threads = f"{cost.threads} torch thread{'s' if cost.threads != 1 else ''}"
    sweep = (f"D={cost.num_depths}" if cost.coarse is None else
             f"coarse-to-fine: D={cost.num_depths} at {cost.coarse[0]}x{cost.coarse[1]}, then "
             f"{cost.narrow_depths} depths per pixel")
    return (f"estimate: {speed}, at most {cost.peak_bytes / 1e9:.2f} GB of tensors, at "
            f"{cost.width}x{cost.height}, {sweep}, {cost.num_views} views, on "
            f"{cost.device} with {threads} (eager steps timed at {cost.probe[0]}x{cost.probe[1]} "
            "and scaled)")


def estimate_line(config: RunConfig, scene: Scene) -> str:
    """``describe_view_cost`` of ``scene_view_cost``, or why there is no estimate (the
    estimator cannot run here: no CUDA device, no checkpoint file); an estimate never stops a
    run (its workers may have what this machine lacks)."""
    return scene_estimate(config, scene)[1]


def scene_estimate(config: RunConfig, scene: Scene) -> tuple[ViewCost | None, str]:
    """(``scene_view_cost``, ``estimate_line``'s line); (None, why not) without an estimate."""
    try:
        cost = scene_view_cost(config, scene)
    except (ValueError, OSError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()
        return None, f"estimate: not available on this machine ({first[0] if first else exc})"
    return cost, describe_view_cost(cost)


def view_seconds(cost: ViewCost) -> float:
    """Seconds of one view as the run infers it: compiled when it compiles, else eagerly."""
    return cost.eager_s if cost.compiled_s is None else cost.compiled_s


def _seconds(seconds: float) -> str:
    """12.3 s, 95 s, 14 min, 3.2 h."""
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 600:
        return f"{seconds:.0f} s"
    if seconds < 3 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
