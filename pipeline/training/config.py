"""Typed training configuration (presets: ``configs/train_*.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from model.config import ModelConfig
from model.hypotheses import DepthSampling
from model.narrow import NarrowSampling
from pipeline.training.samples import SampleSpec


@dataclass(frozen=True)
class SynthData:
    """Synthetic aerial scenes generated (once, cached) from consecutive seeds."""

    first_seed: int = 1000
    num_scenes: int = 40
    """Scenes used for training; a new one is generated every ``new_scene_every_steps``."""
    views_per_scene: int = 20
    sizes: tuple[tuple[int, int], ...] = ((384, 288),)
    """(width, height) the scenes are rendered at: scene k of the pool at sizes[k % len(sizes)]
    (several sizes train on several ground sample distances)."""
    new_scene_every_steps: int = 100
    initial_scenes: int = 4
    config: str | None = None
    """SynthConfig YAML (None: ``configs/synth_default.yaml``)."""


@dataclass(frozen=True)
class SceneFolders:
    """Scenes on disk with ground truth (BlendedMVS, or DTU/MVSNet layout with depth maps)."""

    roots: tuple[str, ...] = ()
    """Scene folders, or parent folders listed by ``list_file``."""
    list_file: str | None = None
    """Text file of scene names (one per line) under each root, e.g. BlendedMVS's training_list.txt."""


@dataclass(frozen=True)
class Validation:
    """Held-out scenes evaluated every epoch at the test setting: synthetic seeds, scene folders
    with ground-truth depth (e.g. BlendedMVS's ``validation_list.txt`` scenes), or both."""

    synth_seeds: tuple[int, ...] = (9000, 9001)
    views_per_scene: int = 12
    sizes: tuple[tuple[int, int], ...] = ((384, 288),)
    """Every seed is rendered at each of these (width, height); metrics are given per size and
    pooled."""
    folders: SceneFolders = field(default_factory=SceneFolders)
    """Held-out scene folders, at their own image size (metrics also under ``...@folders``)."""
    reference_views: int = 2
    """Views evaluated per scene."""
    depth: DepthSampling = field(default_factory=lambda: DepthSampling(128, "inverse_depth"))
    num_source_views: int = 4


@dataclass(frozen=True)
class NarrowTraining:
    """Train the coarse-to-fine sweep's narrow pass (``model.inference.CoarseToFineEngine``).

    Per batch, the frozen coarse network (``coarse_checkpoint``) sweeps the crops halved, with
    a D drawn from ``coarse_depths``; the trained network then classifies the ground truth among
    ``sampling``'s depths around that coarse depth, upsampled, at the crops' full size."""

    sampling: NarrowSampling = field(default_factory=NarrowSampling)
    coarse_checkpoint: str | None = None
    """Weights of the coarse sweep (None: the shipped ``model/weights/d2hc_aerial.pt``)."""
    coarse_depths: tuple[int, int] = (48, 128)
    """The coarse sweep's D is drawn uniformly from this range (inclusive) per batch, so the
    narrow pass learns every spacing ``num_depths: auto`` may give it."""

    def __post_init__(self):
        low, high = self.coarse_depths
        if not 2 <= low <= high:
            raise ValueError(f"narrow.coarse_depths must be 2 <= low <= high, got {self.coarse_depths}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``d2hc train`` needs."""

    model: ModelConfig = field(default_factory=ModelConfig)
    synth: SynthData | None = field(default_factory=SynthData)
    folders: SceneFolders = field(default_factory=SceneFolders)
    samples: SampleSpec = field(default_factory=SampleSpec)
    depth: DepthSampling = field(default_factory=lambda: DepthSampling(64, "inverse_depth"))
    validation: Validation = field(default_factory=Validation)
    narrow: NarrowTraining | None = None
    """Set: train the narrow pass of the coarse-to-fine sweep instead of the full sweep (and
    validate the two passes together, the coarse planes from ``validation.depth``)."""
    init_checkpoint: str | None = None
    """Start from these weights (a d2hc checkpoint) instead of a random initialisation; the
    model config must match ``model``."""
    batch_size: int = 2
    steps: int = 20000
    learning_rate: float = 1e-3
    lr_decay_per_epoch: float = 0.9
    """Multiplied into the learning rate every epoch (paper: 0.9)."""
    warmup_steps: int = 100
    steps_per_epoch: int = 1000
    grad_clip_norm: float = 5.0
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """auto = bf16 autocast on CUDA and on CPUs with AMX/AVX-512-bf16, else fp32."""
    compile: bool = False
    """Compile the training step (torch.compile, as inference does): 1.3x faster per step at
    the shipped recipe's size on a CPU, after a few minutes of compiling once per process."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    torch_threads: int = 0
    seed: int = 0
    checkpoint_every_steps: int = 200
    log_every_steps: int = 10
