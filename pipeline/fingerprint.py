"""Fingerprints: short, stable hashes of a run's inputs, so a rerun can tell what changed.

Each is a 64-character sha256 hex digest of a canonical byte string that is identical across
runs, processes and machines for equal inputs:

- ``scene_fingerprint``: view names, image sizes, K, cam_from_world, depth ranges, neighbour
  indices (ranked) and read transforms. Floats are written with 12 significant digits, so a
  last-bit difference from reading the same cameras with another numpy/BLAS does not change
  the hash, while any change a result could notice does. Image paths (moving the scene folder)
  and pixel contents (too costly to hash) are not included; neither are neighbour scores,
  which only rank the neighbours.
- ``file_fingerprint``: sha256 of a file's bytes (a checkpoint).
- ``config_fingerprint``: sha256 of a config section as canonical JSON (sorted keys, floats
  by ``repr``, which round-trips exactly).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from pipeline.scene import Scene

_SIGNIFICANT_DIGITS = 12


def _float_text(x: float) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return _finite_texts([x])[0]


def _finite_texts(values: list[float]) -> list[str]:
    """``_float_text`` of each of ``values``, all finite: its format in one comprehension (a
    quarter faster than a call per number)."""
    return [f"{x + 0.0:.{_SIGNIFICANT_DIGITS - 1}e}" for x in values]  # + 0.0: -0.0 is 0.0


def _floats_text(values) -> str:
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    if np.isfinite(flat).all():
        return ",".join(_finite_texts(flat.tolist()))
    return ",".join(_float_text(v) for v in flat)


def _camera_texts(scene: Scene) -> list[tuple[str, str]]:
    """Per view (``_floats_text(K)``, ``_floats_text(cam_from_world)``), the finite numbers of
    all views formatted in one pass (a fifth of the cost of one call per array at 10,000
    views)."""
    if not scene.views:
        return []
    numbers = np.concatenate([np.stack([v.K for v in scene.views]).reshape(len(scene.views), -1),
                              np.stack([v.cam_from_world for v in scene.views]).reshape(
                                  len(scene.views), -1)], axis=1).astype(np.float64)
    if not np.isfinite(numbers).all():
        return [(_floats_text(v.K), _floats_text(v.cam_from_world)) for v in scene.views]
    texts = _finite_texts(numbers.reshape(-1).tolist())
    width = numbers.shape[1]       # the 9 numbers of K, then the 16 of cam_from_world
    return [(",".join(texts[i:i + 9]), ",".join(texts[i + 9:i + width]))
            for i in range(0, len(texts), width)]


def scene_fingerprint(scene: Scene) -> str:
    """sha256 hex of what the dense stages read from ``scene`` (see the module docstring)."""
    h = hashlib.sha256()
    h.update(f"d2hc-scene-v1;{len(scene.views)}\n".encode())
    for view, (k_text, cam_text) in zip(scene.views, _camera_texts(scene)):
        t = view.transform
        fields = [
            view.name,
            f"{view.width}x{view.height}",
            k_text,
            cam_text,
            "none" if view.depth_min is None else _float_text(view.depth_min),
            "none" if view.depth_max is None else _float_text(view.depth_max),
            " ".join(str(j) for j, _ in view.neighbors),
            "none" if t is None else f"{t.source_size}{t.resized_size}{t.crop_origin}{t.size}",
        ]
        h.update(("|".join(fields) + "\n").encode())
    if scene.world_offset.any():   # outputs move with it (absent: fingerprints of older runs hold)
        h.update(f"offset|{_floats_text(scene.world_offset)}\n".encode())
    return h.hexdigest()


def file_fingerprint(path: str | Path, block_bytes: int = 1 << 20) -> str:
    """sha256 hex of the bytes of ``path``, read in blocks."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"fingerprint: no file at {path}")
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(block_bytes):
            h.update(block)
    return h.hexdigest()


def _canonical(value, where: str):
    """JSON-ready copy of a config value: mappings with str keys, lists, str, int, float, bool, None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"config fingerprint: key {key!r} at {where or 'top level'} "
                                f"is not a string")
            out[key] = _canonical(item, f"{where}.{key}" if where else key)
        return out
    if isinstance(value, (list, tuple)):
        return [_canonical(item, f"{where}[{i}]") for i, item in enumerate(value)]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (bool, str, type(None))):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        x = float(value)
        if not math.isfinite(x):
            return _float_text(x)
        return x + 0.0
    raise TypeError(f"config fingerprint: value at {where or 'top level'} has type "
                    f"{type(value).__name__}; expected dict, list, str, number, bool or None")


def config_fingerprint(section) -> str:
    """sha256 hex of a config section (dict or dataclass) as canonical JSON."""
    text = json.dumps(_canonical(section, ""), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()
