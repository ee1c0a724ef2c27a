"""Checkpoint files: d2hc's own format and the authors' released layout.

Our format is a ``torch.save`` dict loadable with ``weights_only=True``::

    {"format": "d2hc-checkpoint", "version": 1, "model_config": {...},  # ModelConfig as a dict
     "state_dict": {...}, "metadata": {...}}                             # metadata: plain values

A released checkpoint is ``{"model": state_dict, ...}`` with the key layout of REFERENCE §2; it
is mapped onto the ``model_released`` preset.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from configs import preset_path
from configs.loader import build_dataclass, load_yaml, to_dict
from model.config import ModelConfig
from model.network import DHRMVSNet
from model.released import convert_released_state_dict
from pipeline.io.atomic import atomic_write

FORMAT = "d2hc-checkpoint"
VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "model" / "weights" / "d2hc_aerial.pt"
DEFAULT_NARROW_WEIGHTS = DEFAULT_WEIGHTS.with_name("d2hc_aerial_narrow.pt")
"""The coarse-to-fine sweep's narrow pass (``configs/train_narrow.yaml``)."""


def save_checkpoint(path: str | os.PathLike, net: DHRMVSNet, metadata: dict | None = None,
                    extra: dict | None = None) -> None:
    """Write weights + the model config + metadata atomically (temp file, then rename).

    ``extra`` holds training state (optimizer, step...) that loading the model ignores.
    """
    path = Path(path)
    payload = {"format": FORMAT, "version": VERSION, "model_config": to_dict(net.config),
               "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
               "metadata": dict(metadata or {})}
    if extra:
        payload["extra"] = extra
    with atomic_write(path) as f:
        torch.save(payload, f)


def export_weights(checkpoint: str | os.PathLike, out: str | os.PathLike,
                   metadata: dict | None = None) -> dict:
    """Write the weights of ``checkpoint`` (``d2hc train``'s ``last.pt``, or a released one) to
    ``out`` in our format, without training state, with its metadata plus ``metadata``;
    returns the metadata written."""
    net, found = load_model(checkpoint)
    merged = {**found, **(metadata or {})}
    save_checkpoint(out, net, metadata=merged)
    return merged


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The raw dict of a checkpoint file, loaded with ``weights_only=True``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling errors come in many types
        if "GLOBAL" in str(exc) or "Unsupported global" in str(exc):   # a class or function
            raise ValueError(f"{path}: refused: the file holds objects other than tensors and "
                             "plain values, and d2hc loads checkpoints weights-only (it never runs "
                             "code from one); expected a d2hc or released D2HC-RMVSNet checkpoint"
                             ) from exc
        raise ValueError(f"{path}: not a loadable checkpoint ({type(exc).__name__}); expected a "
                         "torch.save file of a d2hc or released D2HC-RMVSNet model") from exc


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[DHRMVSNet, dict]:
    """Build the network from a checkpoint of either format; returns (net in eval mode, metadata)."""
    path = Path(path)
    data = read_checkpoint(path)
    if isinstance(data, dict) and data.get("format") == FORMAT:
        config = build_dataclass(ModelConfig, data["model_config"], where=f"{path}:model_config")
        state, metadata = data["state_dict"], dict(data.get("metadata", {}))
    elif isinstance(data, dict) and isinstance(data.get("model"), dict):
        config = load_yaml(ModelConfig, preset_path("model_released"))
        try:
            state = convert_released_state_dict(data["model"])
        except KeyError as exc:
            raise ValueError(f"{path}: {exc.args[0]}") from exc
        metadata = {"source": "released", "path": str(path)}
    else:
        raise ValueError(f"{path}: neither a d2hc checkpoint (format={FORMAT!r}) nor a released "
                         "checkpoint (a dict with a 'model' state dict)")
    net = DHRMVSNet(config)
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path}: weights do not fit the model config (missing {sorted(missing)[:5]}, "
                         f"unexpected {sorted(unexpected)[:5]})")
    return net.to(device).eval(), metadata
