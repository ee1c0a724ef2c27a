"""Per-view depth inference on a scene: builds the estimator once, then serves views.

Used by ``d2hc depth`` and the infer stage of ``d2hc run`` (one ``DepthInferencer`` per worker
process). Inputs come from the scene's files; outputs are numpy (H, W) float32 maps.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from model.hypotheses import DepthSampling
from model.narrow import halved_cameras
from pipeline.checkpoints import DEFAULT_NARROW_WEIGHTS, DEFAULT_WEIGHTS, load_model
from pipeline.config import ModelSection
from pipeline.image_io import read_image
from pipeline.runtime import tune_malloc
from pipeline.scene import Scene

log = logging.getLogger(__name__)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("model.device=cuda but no CUDA device is available")
    return torch.device(name)


def checkpoint_path(config: ModelSection) -> Path:
    """The weights file a config points to (the shipped model when unset)."""
    return _weights_file(config.checkpoint, DEFAULT_WEIGHTS, "model.checkpoint",
                         "the shipped weights")


def narrow_checkpoint_path(config: ModelSection) -> Path:
    """The narrow pass's weights file a config points to (the shipped one when unset)."""
    return _weights_file(config.narrow_checkpoint, DEFAULT_NARROW_WEIGHTS,
                         "model.narrow_checkpoint", "the shipped narrow-pass weights")


def _weights_file(value: str | None, shipped: Path, field: str, shipped_name: str) -> Path:
    path = Path(value) if value else shipped
    if not path.is_file():
        raise FileNotFoundError(f"{field if value else shipped_name}: checkpoint {path} does not exist")
    return path


def narrow_pass_available(config: ModelSection) -> bool:
    """Whether the network may run a narrow pass: ``model.passes`` is not single, and its
    weights are configured or shipped (absent shipped weights make auto sweep once)."""
    return config.passes != "single" and (config.narrow_checkpoint is not None
                                           or DEFAULT_NARROW_WEIGHTS.is_file())


def coarse_levels(config: ModelSection, width: int, height: int) -> int:
    """How often a width x height view is halved for the coarse sweep of the coarse-to-fine
    network; 0 = a single sweep at the input size (``model.passes`` single, the plane sweep, or
    auto on views under 2 x ``coarse_to_fine.coarse_size_px``). coarse_to_fine halves at least
    once."""
    if config.estimator != "network" or config.passes == "single":
        return 0
    if config.passes == "auto" and not narrow_pass_available(config):
        return 0    # no narrow-pass weights shipped: the single sweep
    levels = config.coarse_to_fine.levels(width, height)
    return max(levels, 1) if config.passes == "coarse_to_fine" else levels


def coarse_cameras(K: np.ndarray, levels: int) -> np.ndarray:
    """K (..., 3, 3) of views halved ``levels`` times (``model.narrow.halve_views``)."""
    K = np.asarray(K, dtype=np.float64)
    for _ in range(levels):
        K = halved_cameras(K)
    return K


def coarse_size(width: int, height: int, levels: int) -> tuple[int, int]:
    """Size of the views the coarse sweep sees (padded to multiples of 4 * 2**levels, halved)."""
    multiple = 4 * 2 ** levels
    return (-(-width // multiple) * multiple >> levels, -(-height // multiple) * multiple >> levels)


def resolve_estimator(config: ModelSection) -> ModelSection:
    """The model section to run: the network, unless it has no weights to load.

    With ``estimator = network``, no ``checkpoint`` and no shipped weights file (the shipped
    model is still training), the classical plane sweep runs instead, with a warning. An
    explicit ``checkpoint`` that is missing stays an error (``checkpoint_path``).
    """
    if config.estimator == "network" and config.checkpoint is None and not DEFAULT_WEIGHTS.is_file():
        log.warning("no shipped weights at %s yet: using the classical plane sweep "
                    "(model.estimator=planesweep); pass model.checkpoint=FILE to run the network",
                    DEFAULT_WEIGHTS)
        return replace(config, estimator="planesweep")
    return config


@dataclass(frozen=True)
class ViewBatch:
    """Tensors of one reference view and its sources, batch size 1 (shapes as the network's)."""

    images: torch.Tensor           # (1, V, 3, H, W) float in [0, 1]
    K: torch.Tensor                # (1, V, 3, 3)
    cam_from_world: torch.Tensor   # (1, V, 4, 4)
    depth_min: torch.Tensor        # (1,)
    depth_max: torch.Tensor        # (1,)


def view_batch(scene: Scene, index: int, num_source_views: int, device: torch.device
               ) -> ViewBatch:
    """Read the reference view ``index`` and its best ``num_source_views`` neighbours."""
    ref = scene.views[index]
    sources = scene.neighbor_indices(index, num_source_views)
    if not sources:
        raise ValueError(f"view {ref.name}: no source views (pair list gives it no neighbours)")
    if ref.depth_min is None or ref.depth_max is None:
        raise ValueError(f"view {ref.name}: no depth range (cam file or sparse points needed)")
    views = [ref] + [scene.views[j] for j in sources]
    for v in views[1:]:
        if (v.width, v.height) != (ref.width, ref.height):
            raise ValueError(f"view {v.name} is {v.width}x{v.height} but reference {ref.name} is "
                             f"{ref.width}x{ref.height}: read the scene with --max-size so all match")
    images = np.stack([read_image(v) for v in views]).astype(np.float32) / 255.0
    images = torch.from_numpy(images).permute(0, 3, 1, 2)[None]
    K = torch.from_numpy(np.stack([v.K for v in views]))[None]
    T = torch.from_numpy(np.stack([v.cam_from_world for v in views]))[None]
    return ViewBatch(images.to(device), K.to(device), T.to(device),
                     torch.tensor([ref.depth_min], dtype=torch.float64, device=device),
                     torch.tensor([ref.depth_max], dtype=torch.float64, device=device))


def view_sampling(sampling: DepthSampling, batch: ViewBatch, levels: int = 0) -> DepthSampling:
    """``sampling`` with D resolved for this view when it is "auto" (``DepthSampling.for_view``),
    at the size its sweep runs at (halved ``levels`` times for a coarse sweep)."""
    height, width = batch.images.shape[-2:]
    width, height = coarse_size(width, height, levels) if levels else (width, height)
    resolved = sampling.for_view(coarse_cameras(batch.K[0].cpu().numpy(), levels),
                                 batch.cam_from_world[0].cpu().numpy(),
                                 float(batch.depth_min[0]), float(batch.depth_max[0]), width,
                                 height)
    if sampling.is_auto:
        log.debug("auto depth sampling: D = %d", resolved.num_depths)
    return resolved


def scene_view_sampling(scene: Scene, index: int, config: ModelSection) -> DepthSampling:
    """The depth sampling view ``index`` is inferred with: ``config.depth`` with D resolved
    from the view and its sources' cameras when it is "auto" (``DepthSampling.for_view``);
    ValueError for a view without a depth range."""
    view = scene.views[index]
    if view.depth_min is None or view.depth_max is None:
        raise ValueError(f"view {view.name}: no depth range (cam file or sparse points needed)")
    if not config.depth.is_auto:
        return config.depth
    sources = scene.neighbor_indices(index, config.num_source_views)
    views = [view] + [scene.views[j] for j in sources]
    levels = coarse_levels(config, view.width, view.height)
    width, height = coarse_size(view.width, view.height, levels) if levels else (view.width,
                                                                                 view.height)
    return config.depth.for_view(coarse_cameras(np.stack([v.K for v in views]), levels),
                                 np.stack([v.cam_from_world for v in views]),
                                 view.depth_min, view.depth_max, width, height)


def describe_sweep(scene: Scene, index: int, config: ModelSection) -> str:
    """How view ``index`` is swept, for logs: "D=128 (inverse_depth)", or for the two passes
    "coarse-to-fine: D=128 (inverse_depth) at 384x288, then 8 depths per pixel at 768x576"."""
    view = scene.views[index]
    planes = f"D={scene_view_sampling(scene, index, config).num_depths} ({config.depth.spacing})"
    levels = coarse_levels(config, view.width, view.height)
    if not levels:
        return planes
    width, height = coarse_size(view.width, view.height, levels)
    return (f"coarse-to-fine: {planes} at {width}x{height}, then "
            f"{config.coarse_to_fine.num_hypotheses} depths per pixel at {view.width}x{view.height}")


def relative_depth_step(scene: Scene, index: int, config: ModelSection, depth: float) -> float:
    """The relative spacing (step / depth) of view ``index``'s final depth hypotheses at
    ``depth``: the sweep's, with the D it is inferred with (``num_depths``, or what "auto"
    resolves to for it), times ``coarse_to_fine.step_ratio`` behind a coarse sweep (the narrow
    pass's spacing)."""
    view = scene.views[index]
    sampling = scene_view_sampling(scene, index, config)
    intervals = sampling.num_depths - 1
    if sampling.spacing == "inverse_depth":
        step = depth * (1.0 / view.depth_min - 1.0 / view.depth_max) / intervals
    else:
        step = (view.depth_max - view.depth_min) / intervals / depth
    if coarse_levels(config, view.width, view.height):
        step *= config.coarse_to_fine.step_ratio
    return step


class DepthInferencer:
    """Holds the estimator (loaded once) and infers depth + probability for scene views."""

    def __init__(self, config: ModelSection):
        self.config = config
        self.device = resolve_device(config.device)
        threads = config.torch_threads or os.cpu_count() or 1
        if self.device.type == "cpu" and torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        torch.set_flush_denormal(True)   # denormals make CPU kernels many times slower
        tune_malloc()
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True    # one image size per run: tune convs once
        self._warm: set[tuple[int, ...]] = set()  # (V, 3, H, W) compiled for (``warm_up``)
        from model.estimators import ESTIMATORS

        if config.estimator not in ESTIMATORS:
            raise ValueError(f"model.estimator {config.estimator!r}: no such estimator; "
                             f"expected one of {', '.join(ESTIMATORS)}")
        self.metadata = {"estimator": config.estimator}
        self.estimators = ESTIMATORS[config.estimator].build(config, self._load_weights)
        single = self.estimators.for_levels(0)
        log.info("depth by the %s on %s, in %s%s", config.estimator, self.device,
                 str(single.dtype).removeprefix("torch."), ", compiled" if single.compiled else "")

    def _load_weights(self, which: str):
        """The network (which: "network", its metadata kept) or the narrow pass's ("narrow")."""
        path = checkpoint_path(self.config) if which == "network" else \
            narrow_checkpoint_path(self.config)
        net, metadata = load_model(path, self.device)
        if which == "network":
            self.metadata = metadata
        log.info("loaded %s (%s) on %s", path, metadata.get("name", "checkpoint"), self.device)
        return net

    def infer(self, scene: Scene, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Depth (H, W) and probability (H, W) of view ``index``, float32 numpy."""
        return self._estimate(view_batch(scene, index, self.config.num_source_views, self.device))

    def infer_views(self, scene: Scene, indices: Sequence[int]
                    ) -> Iterator[tuple[int, tuple[np.ndarray, np.ndarray] | Exception]]:
        """``infer`` of each view in turn, reading the next view's images while the current one
        is computed (one reader thread; image decoding releases the GIL). Yields (index,
        (depth, prob)), or (index, the exception) for a view that could not be read or
        inferred, and goes on with the next."""
        read = functools.partial(view_batch, scene, num_source_views=self.config.num_source_views,
                                 device=self.device)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="d2hc-read") as reader:
            pending = reader.submit(read, indices[0]) if indices else None
            for k, index in enumerate(indices):
                batch_future = pending
                pending = reader.submit(read, indices[k + 1]) if k + 1 < len(indices) else None
                try:
                    yield index, self._estimate(batch_future.result())
                except Exception as exc:  # recorded per view by the caller
                    yield index, exc

    def warm_up(self, batch: ViewBatch) -> None:
        """Compile the network's graphs for ``batch``'s shapes now, on a three-plane sweep, taking
        turns with the other processes of this machine (``pipeline.compile_cache``): the first
        compiles, the others then load the graphs from inductor's cache. Once per shape; nothing
        to do for an eager engine or the plane sweep."""
        shape = tuple(batch.images.shape[1:])
        height, width = shape[-2:]
        levels = coarse_levels(self.config, width, height)
        estimator = self.estimators.for_levels(levels)
        if not estimator.compiled or shape in self._warm:
            return
        from pipeline.compile_cache import compile_turn

        planes = DepthSampling(3, self.config.depth.spacing).hypotheses(batch.depth_min,
                                                                         batch.depth_max).float()
        with compile_turn(f"{width}x{height}x{shape[0]}") as waited:
            start = time.perf_counter()
            estimator.warm_up(batch.images, batch.K, batch.cam_from_world, planes,
                              self.config.prob_radius, self.config.refinement)
        self._warm.add(shape)
        log.info("network compiled for %dx%d, %d views in %.1f s (%.1f s waiting for another "
                 "process's compile)", width, height, shape[0], time.perf_counter() - start, waited)

    def _estimate(self, batch: ViewBatch) -> tuple[np.ndarray, np.ndarray]:
        height, width = batch.images.shape[-2:]
        levels = coarse_levels(self.config, width, height)
        hyp = view_sampling(self.config.depth, batch, levels).hypotheses(batch.depth_min,
                                                                         batch.depth_max).float()
        self.warm_up(batch)
        est = self.estimators.for_levels(levels).estimate(
            batch.images, batch.K, batch.cam_from_world, hyp, self.config.prob_radius,
            self.config.refinement)
        return (est.depth[0].float().cpu().numpy(), est.prob[0].float().cpu().numpy())
