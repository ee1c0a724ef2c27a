"""The training loop: samples -> DH-RMVSNet logits -> cross-entropy, with checkpoints and resume.

Each step draws ``batch_size`` samples (several crops per step) from the scene pool, runs the
training forward over the training depth sampling (``SweepEngine.logits``: the depth step the
product's inference runs, compiled with ``compile``) and applies Adam. Every ``checkpoint_every``
steps the model, optimizer, step, RNG states and the log so far are written atomically to
``OUT/last.pt``; ``--resume`` continues from it exactly. Every epoch the model is validated on
held-out scenes at the test setting and ``OUT/curve.png`` is redrawn.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from configs.loader import to_dict
from model.hypotheses import DepthSampling
from model.inference import CoarseToFineEngine, SweepEngine
from model.loss import depth_classification_loss, narrow_classification_loss
from model.narrow import halve_views, inverse_depth_step, upsample_depth
from model.network import DHRMVSNet
from model.precision import cpu_supports_bf16
from pipeline.checkpoints import DEFAULT_WEIGHTS, load_model, read_checkpoint, save_checkpoint
from pipeline.io.atomic import write_text_atomic
from pipeline.training.config import TrainConfig
from pipeline.training.data import folder_scenes, synth_scene, synth_seeds
from pipeline.training.samples import SceneSamples, collate
from pipeline.training.validate import plot_curves, validate

log = logging.getLogger(__name__)


def training_precision(config: TrainConfig, device: torch.device) -> str:
    """The autocast precision of the training step: ``auto`` is bf16 on CUDA and on CPUs with
    AMX / AVX-512-bf16 (no loss scaling needed, unlike fp16), fp32 elsewhere."""
    if config.precision != "auto":
        return config.precision
    return "bf16" if (device.type == "cuda" or cpu_supports_bf16()) else "fp32"


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up, then x``lr_decay_per_epoch`` per epoch (continuous)."""
    warm = min(1.0, (step + 1) / max(config.warmup_steps, 1))
    return config.learning_rate * warm * config.lr_decay_per_epoch ** (step / config.steps_per_epoch)


class ScenePool:
    """Scenes to draw from; synthetic ones are generated as the step count grows."""

    def __init__(self, config: TrainConfig, cache_dir: Path):
        self.config, self.cache_dir = config, cache_dir
        self.folder_samplers = [SceneSamples(s, config.samples) for s in folder_scenes(config.folders)]
        self.synth_samplers: dict[int, SceneSamples] = {}

    def update(self, step: int) -> None:
        data = self.config.synth
        if data is None:
            return
        for k, seed in enumerate(synth_seeds(data, step)):
            if seed not in self.synth_samplers:
                size = data.sizes[k % len(data.sizes)]
                scene = synth_scene(self.cache_dir, seed, data.views_per_scene, size, data.config)
                self.synth_samplers[seed] = SceneSamples(scene, self.config.samples)

    def draw(self, rng: np.random.Generator):
        samplers = self.folder_samplers + list(self.synth_samplers.values())
        if not samplers:
            raise ValueError("no training scenes: configure synth and/or folders")
        return samplers[int(rng.integers(len(samplers)))].draw(rng)


class NarrowTargets:
    """The narrow pass's hypotheses for a batch: the frozen coarse sweep over the halved crops
    (``TrainConfig.narrow``), upsampled, and the narrow depths around it."""

    def __init__(self, config: TrainConfig, device: torch.device):
        self.narrow = config.narrow
        path = _weights_path(self.narrow.coarse_checkpoint) if self.narrow.coarse_checkpoint \
            else DEFAULT_WEIGHTS
        net, _ = load_model(path, device)
        self.engine = SweepEngine(net, "fp32")

    def two_pass(self, fine: SweepEngine) -> CoarseToFineEngine:
        """The frozen coarse sweep with ``fine`` as its narrow pass (validation runs both)."""
        return CoarseToFineEngine(self.engine, fine, self.narrow.sampling)

    def hypotheses(self, batch: dict[str, torch.Tensor], spacing: str,
                   rng: np.random.Generator) -> torch.Tensor:
        """(B, K, h, w) ascending depths around the coarse sweep's depth of each crop."""
        low, high = self.narrow.coarse_depths
        planes = DepthSampling(int(rng.integers(low, high + 1)), spacing).hypotheses(
            batch["depth_min"], batch["depth_max"]).float()
        images, K = halve_views(batch["images"], batch["K"])
        coarse = self.engine.estimate(images, K, batch["cam_from_world"], planes, 1, "parabola")
        centre = upsample_depth(coarse.depth, *batch["images"].shape[-2:])
        return self.narrow.sampling.hypotheses(centre, inverse_depth_step(planes))


def _weights_path(path: str) -> Path:
    """``path``, or when it is relative and not found here, relative to the folder holding
    ``model/`` (so ``model/weights/d2hc_aerial.pt`` in a preset works from anywhere)."""
    found = Path(path)
    if found.is_file() or found.is_absolute():
        return found
    return DEFAULT_WEIGHTS.parents[2] / found


def _to_tensors(batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


def train(config: TrainConfig, out_dir: Path, resume: bool = False, max_steps: int | None = None,
          device: torch.device | None = None) -> dict:
    """Train (or continue) and return the last log entry. ``max_steps`` caps this call's steps."""
    from pipeline.inference import resolve_device

    out_dir.mkdir(parents=True, exist_ok=True)
    device = device or resolve_device(config.device)
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    # Gradients of saturated LSTM gates underflow into denormals, which run 5-30x slower on
    # x86 CPUs (measured: 3.9 s/step flushed vs 12-136 s/step not). Flush them to zero.
    torch.set_flush_denormal(True)
    torch.manual_seed(config.seed)
    net = DHRMVSNet(config.model).to(device)
    if config.init_checkpoint and not resume:
        start, _ = load_model(_weights_path(config.init_checkpoint), device)
        if start.config != config.model:
            raise ValueError(f"init_checkpoint {config.init_checkpoint}: its model config differs "
                             "from the training config's model")
        net.load_state_dict(start.state_dict())
        log.info("starting from the weights of %s", config.init_checkpoint)
    targets = NarrowTargets(config, device) if config.narrow else None
    engine = SweepEngine(net, training_precision(config, device), config.compile)
    # validation as inference runs: the fast path when compiling, else the fp32 reference
    validation_engine = SweepEngine(net, "auto" if config.compile else "fp32", config.compile)
    if targets is not None:   # the narrow pass is validated behind the coarse sweep
        validation_engine = targets.two_pass(validation_engine)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    rng = np.random.default_rng(config.seed)
    step, history = 0, {"train": [], "val": []}
    last = out_dir / "last.pt"
    if resume:
        if not last.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint {last}")
        data = read_checkpoint(last)
        net.load_state_dict(data["state_dict"])
        extra = data["extra"]
        optimizer.load_state_dict(extra["optimizer"])
        step = int(extra["step"])
        history = json.loads(extra["history"])
        rng.bit_generator.state = json.loads(extra["numpy_rng"])
        torch.set_rng_state(extra["torch_rng"])
        log.info("resumed from %s at step %d", last, step)
    write_text_atomic(out_dir / "train_config.json", json.dumps(to_dict(config), indent=1))
    pool = ScenePool(config, out_dir.parent / "scene_cache")
    end = config.steps if max_steps is None else min(config.steps, step + max_steps)
    window: list[dict] = []
    tick = time.perf_counter()
    net.train()
    while step < end:
        pool.update(step)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, step)
        batch = _to_tensors(collate([pool.draw(rng) for _ in range(config.batch_size)]), device)
        if targets is None:
            hyp = config.depth.hypotheses(batch["depth_min"], batch["depth_max"]).float()
        else:
            with torch.no_grad():
                hyp = targets.hypotheses(batch, config.depth.spacing, rng)
        logits = engine.logits(batch["images"], batch["K"], batch["cam_from_world"], hyp)
        if targets is None:
            loss, stats = depth_classification_loss(logits, batch["gt_depth"], batch["depth_min"],
                                                    batch["depth_max"], config.depth)
        else:
            loss, stats = narrow_classification_loss(logits, batch["gt_depth"], hyp,
                                                     config.narrow.sampling)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip_norm)
        optimizer.step()
        step += 1
        window.append({"loss": loss.item(), "bin_accuracy": stats["bin_accuracy"].item(),
                       "grad_norm": float(grad_norm)})
        if step % config.log_every_steps == 0 or step == end:
            now = time.perf_counter()
            entry = {"step": step, "lr": learning_rate(config, step - 1),
                     "s_per_step": (now - tick) / len(window),
                     **{k: float(np.mean([w[k] for w in window])) for k in window[0]}}
            history["train"].append(entry)
            log.info("step %d  loss %.3f  bin acc %.3f  lr %.2e  %.2f s/step  scenes %d", step,
                     entry["loss"], entry["bin_accuracy"], entry["lr"], entry["s_per_step"],
                     len(pool.synth_samplers) + len(pool.folder_samplers))
            window, tick = [], now
        if step % config.steps_per_epoch == 0 or step == end:
            net.eval()
            try:
                metrics = validate(validation_engine, config, out_dir.parent / "scene_cache", device)
            except Exception as exc:   # the steps trained so far are saved all the same
                log.error("validation at step %d failed: %s", step, exc)
                metrics = {"error": f"{type(exc).__name__}: {exc}"}
            net.train()
            if not metrics:
                log.info("validation at step %d: no held-out scenes (validation.synth_seeds and "
                         "validation.folders are empty)", step)
            history["val"].append({"step": step, **metrics})
            log.info("validation at step %d: %s", step, json.dumps(metrics))
            plot_curves(history, out_dir / "curve.png")
        if step % config.checkpoint_every_steps == 0 or step == end:
            _save(last, net, optimizer, step, history, rng, config)
    return history["train"][-1] if history["train"] else {}


def _save(path: Path, net, optimizer, step, history, rng, config: TrainConfig) -> None:
    extra = {"optimizer": optimizer.state_dict(), "step": step, "history": json.dumps(history),
             "numpy_rng": json.dumps(rng.bit_generator.state), "torch_rng": torch.get_rng_state()}
    meta = {"name": "d2hc-aerial", "steps": step, "train_config": json.dumps(to_dict(config))}
    save_checkpoint(path, net, metadata=meta, extra=extra)
    log.info("checkpoint %s (step %d)", path, step)
