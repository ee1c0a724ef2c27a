"""Validation on held-out synthetic scenes at the test setting, and the training curve plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fusion.metrics import depth_metrics
from model.inference import SweepEngine
from pipeline.image_io import read_depth_gt
from pipeline.io.atomic import atomic_write
from pipeline.inference import view_batch
from pipeline.training.config import TrainConfig
from pipeline.scene import Scene
from pipeline.training.data import folder_scenes, synth_scene


def validation_scenes(config: TrainConfig, cache_dir: Path) -> dict[str, list[Scene]]:
    """The held-out scenes by group: one group per synthetic size (``"384x288"``: every seed
    rendered at that size), and ``"folders"`` for ``validation.folders``; empty groups left out."""
    val = config.validation
    groups: dict[str, list[Scene]] = {}
    if val.synth_seeds:
        for size in val.sizes:
            groups[f"{size[0]}x{size[1]}"] = [
                synth_scene(cache_dir, seed, val.views_per_scene, size,
                            config.synth.config if config.synth else None)
                for seed in val.synth_seeds]
    if val.folders.roots:
        groups["folders"] = folder_scenes(val.folders, "validation")
    return groups


def validate(engine: SweepEngine, config: TrainConfig, cache_dir: Path, device: torch.device,
             groups: dict[str, list[Scene]] | None = None) -> dict[str, float]:
    """Depth metrics (before filtering) over ``reference_views`` views of each held-out scene
    (``groups``, default ``validation_scenes``), estimated by ``engine`` (the training network
    in eval mode); {} when there is no held-out scene.

    Views are spread evenly over each scene; GT-valid pixels are pooled over all scenes (keys
    ``within_1pct`` ...) and, with several groups, also per group (``within_1pct@768x576``,
    ``within_1pct@folders`` ...).
    """
    val = config.validation
    groups = validation_scenes(config, cache_dir) if groups is None else groups
    preds: dict[str, list] = {key: [] for key in groups}
    gts: dict[str, list] = {key: [] for key in groups}
    for key, scenes in groups.items():
        for scene in scenes:
            with_gt = [i for i, v in enumerate(scene.views) if v.depth_gt_path]
            picks = np.linspace(0, len(with_gt) - 1, val.reference_views).round().astype(int)
            for index in (with_gt[k] for k in np.unique(picks)):
                batch = view_batch(scene, int(index), val.num_source_views, device)
                hyp = val.depth.hypotheses(batch.depth_min, batch.depth_max).float()
                est = engine.estimate(batch.images.float(), batch.K, batch.cam_from_world, hyp)
                preds[key].append(est.depth[0].cpu().numpy().ravel())
                gts[key].append(read_depth_gt(scene.views[int(index)]).ravel())
    if not any(preds.values()):
        return {}

    def metrics(p, g, suffix=""):
        found = depth_metrics(np.concatenate(p), np.concatenate(g))
        return {k + suffix: float(v) for k, v in found.items() if k.startswith(("abs_rel", "within"))}

    out = metrics([a for k in preds for a in preds[k]], [a for k in gts for a in gts[k]])
    if len(groups) > 1:
        for key in preds:
            out.update(metrics(preds[key], gts[key], f"@{key}"))
    return out


def plot_curves(history: dict, path: Path) -> None:
    """Loss and bin accuracy per logged step, validation share within 1% per epoch -> PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train, val = history["train"], history["val"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        steps = [e["step"] for e in train]
        axes[0].plot(steps, [e["loss"] for e in train], lw=0.8, label="cross-entropy")
        axes[0].set_xlabel("step")
        axes[0].set_ylabel("training loss")
        twin = axes[0].twinx()
        twin.plot(steps, [e["bin_accuracy"] for e in train], lw=0.8, color="tab:orange", label="bin accuracy")
        twin.set_ylabel("bin accuracy")
    val = [e for e in val if "within_1pct" in e]          # failed validations have no metrics
    if val:
        steps = [e["step"] for e in val]
        keys = ["within_0.5pct", "within_1pct", "within_2pct"]
        keys += sorted(k for k in val[-1] if k.startswith("within_1pct@"))
        for key in keys:
            axes[1].plot(steps, [e.get(key, np.nan) for e in val], marker="o",
                         label=key.replace("_", " "))
        axes[1].set_xlabel("step")
        axes[1].set_ylabel("share of valid pixels (held-out scenes)")
        axes[1].set_ylim(0, 1)
        axes[1].legend()
    fig.tight_layout()
    with atomic_write(path) as f:
        fig.savefig(f, dpi=90, format="png")
    plt.close(fig)
