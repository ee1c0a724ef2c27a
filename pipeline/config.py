"""Typed configuration of a run (``configs/pipeline_default.yaml`` holds the defaults).

Sections map onto stages: ``scene`` and ``model`` feed the infer stage. Later stages add their
own sections. Values can be overridden from the command line with ``--set section.key=value``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from model.hypotheses import DepthSampling


@dataclass(frozen=True)
class SceneSection:
    """How the scene is read."""

    max_size_px: int | None = None
    """Longest image side the network sees (images are resized and cropped); None = file size."""
    size_multiple: int = 4
    """Width and height are cropped to multiples of this (the network needs 4)."""


@dataclass(frozen=True)
class ModelSection:
    """Which depth estimator runs and how."""

    estimator: Literal["network", "planesweep"] = "network"
    """DH-RMVSNet, or the classical ZNCC plane sweep (the baseline every model is measured against)."""
    checkpoint: str | None = None
    """Weights file (ours or the authors' released layout); None = the shipped model."""
    depth: DepthSampling = field(default_factory=DepthSampling)
    """Number and spacing of depth hypotheses over each view's range."""
    num_source_views: int = 4
    """Source views per reference view (its best-ranked neighbours)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto = CUDA when present, else CPU."""
    torch_threads: int = 0
    """torch intra-op threads per process; 0 = all cores (inside Dask: cores per worker)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs, one section per concern."""

    scene: SceneSection = field(default_factory=SceneSection)
    model: ModelSection = field(default_factory=ModelSection)


def load_run_config(path: str | None = None, overrides: list[str] | None = None) -> RunConfig:
    """Defaults, then the YAML file ``path`` (partial is fine), then ``key=value`` overrides."""
    from configs.loader import apply_overrides, build_dataclass, to_dict
    import yaml

    config = RunConfig()
    if path:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: top level must be a mapping of config sections")
        merged = to_dict(config)
        for section, values in data.items():
            if section not in merged:
                raise ValueError(f"{path}: unknown config section {section!r} "
                                 f"(known: {', '.join(merged)})")
            if not isinstance(values, dict):
                raise ValueError(f"{path}: section {section!r} must be a mapping")
            _deep_update(merged[section], values, f"{path}:{section}")
        config = build_dataclass(RunConfig, merged, where=str(path))
    return apply_overrides(config, overrides or [])


def _deep_update(target: dict, values: dict, where: str) -> None:
    for key, value in values.items():
        if key not in target:
            raise ValueError(f"{where}: unknown key {key!r} (known: {', '.join(target)})")
        if isinstance(target[key], dict) and isinstance(value, dict):
            _deep_update(target[key], value, f"{where}.{key}")
        else:
            target[key] = value
