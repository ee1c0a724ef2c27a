"""Inference sizing: resize each view to a maximum side, then crop to a multiple of a stride.

Convention:
    Integer pixel centres (``pipeline/scene/model.py``). Resizing the file image from (W0, H0) to
    (Wr, Hr) scales x by ``sx = Wr / W0`` (y likewise) and maps a pixel centre x to
    ``(x + 0.5) * sx - 0.5`` (OpenCV's resize grid); the crop then subtracts its origin (ox, oy).
    As a matrix, ``view_from_source = [[sx, 0, 0.5 sx - 0.5 - ox], [0, sy, 0.5 sy - 0.5 - oy],
    [0, 0, 1]]`` (view pixels from file-image pixels) and ``K_view = view_from_source @ K_source``.

The crop is centred (``origin = (Wr - Wc) // 2, (Hr - Hc) // 2``): it drops at most
``multiple - 1`` pixels per axis, the odd one on the right / bottom.

The maximum side (``scene.max_size_px``) is a number of pixels, None (the file's size) or
``"auto"``: at most ``AUTO_MAX_SIZE_PX``, so that multi-megapixel photos are never run through
the network at full size unless asked for. Images are never upscaled, so ``auto`` reads an
image of at most ``AUTO_MAX_SIZE_PX`` px exactly as None does.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Literal

import numpy as np

from pipeline.scene import ImageTransform, Scene, View

AUTO_MAX_SIZE_PX = 768
"""``scene.max_size_px: auto`` caps the longest side at this: BlendedMVS's image size
(768x576), the size the network is trained for."""

MaxSize = int | Literal["auto"] | None
"""A longest side in pixels, "auto" (at most ``AUTO_MAX_SIZE_PX``) or None (the file's size)."""


def size_cap(max_size: MaxSize) -> int | None:
    """The longest side ``max_size`` allows, in pixels (None: no limit)."""
    return AUTO_MAX_SIZE_PX if max_size == "auto" else max_size


def view_from_source(transform: ImageTransform) -> np.ndarray:
    """(3, 3) affine map from file-image pixels to view pixels for ``transform``."""
    (w0, h0), (wr, hr) = transform.source_size, transform.resized_size
    ox, oy = transform.crop_origin
    sx, sy = wr / w0, hr / h0
    return np.array([[sx, 0.0, 0.5 * sx - 0.5 - ox],
                     [0.0, sy, 0.5 * sy - 0.5 - oy],
                     [0.0, 0.0, 1.0]])


def source_camera(view: View) -> tuple[np.ndarray, tuple[int, int]]:
    """(K of the file image, its (width, height)): ``view`` with its transform undone."""
    if view.transform is None:
        return view.K.copy(), (view.width, view.height)
    return np.linalg.solve(view_from_source(view.transform), view.K), view.transform.source_size


def _source_size(view: View) -> tuple[int, int]:
    """(width, height) of ``view``'s file image."""
    return view.transform.source_size if view.transform is not None else (view.width, view.height)


def plan_transform(source_size: tuple[int, int], max_size: MaxSize = None,
                   multiple: int = 4) -> ImageTransform:
    """The resize (never up) to ``max(w, h) <= max_size`` and centred crop to ``multiple``."""
    max_size = size_cap(max_size)
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    if max_size is not None and max_size < multiple:
        raise ValueError(f"max_size {max_size} must be >= multiple {multiple}")
    w0, h0 = source_size
    scale = 1.0 if max_size is None or max(w0, h0) <= max_size else max_size / max(w0, h0)
    wr, hr = (max(1, math.floor(n * scale + 0.5)) for n in (w0, h0))
    wc, hc = wr - wr % multiple, hr - hr % multiple
    if wc == 0 or hc == 0:
        raise ValueError(f"image of {w0}x{h0} px resized to {wr}x{hr} is smaller than "
                         f"the size multiple {multiple}")
    return ImageTransform((w0, h0), (wr, hr), ((wr - wc) // 2, (hr - hc) // 2), (wc, hc))


def fit_view(view: View, max_size: MaxSize = None, multiple: int = 4) -> View:
    """``view`` re-planned from its file image: new size, K and transform (None if identity);
    ``view`` itself when it is read as stored and stays so (most views of most scenes)."""
    transform = plan_transform(_source_size(view), max_size, multiple)
    if view.transform is None and transform.is_identity:
        return view
    K_source, _ = source_camera(view)
    K = view_from_source(transform) @ K_source
    return view.with_(width=transform.size[0], height=transform.size[1], K=K,
                      transform=None if transform.is_identity else transform)


def fit_scene(scene: Scene, max_size: MaxSize = None, multiple: int = 4) -> Scene:
    """Every view resized so ``max(width, height) <= max_size`` (never upscaled, None = keep,
    "auto" = ``AUTO_MAX_SIZE_PX``) and centre-cropped to multiples of ``multiple``.
    Idempotent: always planned from the file."""
    return scene.with_views(fit_view(v, max_size, multiple) for v in scene.views)


def resolve_max_size(max_size: MaxSize, scene: Scene) -> int | None:
    """The number of pixels (or None) that ``max_size`` means for ``scene``: "auto" is
    ``AUTO_MAX_SIZE_PX`` when some file image's longest side exceeds it, else None (every view is
    read at its file size, as without a limit, so the run's fingerprints are those of None);
    numbers and None as they are."""
    if max_size != "auto":
        return max_size
    longest = max((max(_source_size(v)) for v in scene.views), default=0)
    return AUTO_MAX_SIZE_PX if longest > AUTO_MAX_SIZE_PX else None


def describe_sizing(max_size: MaxSize, scene: Scene) -> str | None:
    """One line saying what ``scene.max_size_px: auto`` did to ``scene`` (read with it), e.g.
    "scene.max_size_px auto: 4000x3000 photos resized to 768x576 (set scene.max_size_px to
    choose)"; None for any other ``max_size``."""
    if max_size != "auto":
        return None
    sizes = Counter((_source_size(v), (v.width, v.height)) for v in scene.views)
    several = len(sizes) > 1
    parts, small = [], False
    for ((w0, h0), (w, h)), n in sorted(sizes.items(), key=lambda kv: -kv[1]):
        count = f" ({n} view{'s' if n > 1 else ''})" if several else ""
        if max(w0, h0) > AUTO_MAX_SIZE_PX:
            parts.append(f"{w0}x{h0} photos{count} resized to {w}x{h}")
        else:
            small = True
            cropped = f", cropped to {w}x{h}" if (w, h) != (w0, h0) else ""
            parts.append(f"{w0}x{h0} photos{count} read at their size{cropped}")
    cap = f"auto resizes photos over {AUTO_MAX_SIZE_PX} px; " if small else ""
    return (f"scene.max_size_px auto: {'; '.join(parts)} ({cap}set scene.max_size_px to "
            "choose)")


def check_scene_sizes(scene: Scene, multiple: int = 4, max_size: int | None = None) -> None:
    """ValueError naming the views whose size the network cannot take, and the accepted sizes."""
    bad = [v for v in scene.views
           if v.width % multiple or v.height % multiple
           or (max_size is not None and max(v.width, v.height) > max_size)]
    if not bad:
        return
    accepted = f"width and height multiples of {multiple}"
    if max_size is not None:
        accepted += f", longer side at most {max_size} px"
    listed = ", ".join(f"{v.name} ({v.width}x{v.height}, {v.image_path})" for v in bad[:5])
    more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
    raise ValueError(f"scene {scene.root}: view size not accepted for {listed}{more}; "
                     f"accepted: {accepted} (fit_scene / --max-size resizes and crops)")
