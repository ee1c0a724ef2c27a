"""Portable float maps (PFM), the depth format of MVSNet, BlendedMVS and most MVS tools.

Format: a header line ``Pf`` (1 channel) or ``PF`` (3 channels), a line ``W H``, a line holding a
scale whose sign gives the byte order (negative = little endian), then float32 rows stored
bottom to top. Arrays here are top to bottom: ``(H, W)`` or ``(H, W, 3)`` float32.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_write


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file into a (H, W) or (H, W, 3) float32 array, rows top to bottom."""
    path = Path(path)
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file (header {kind[:8]!r}, expected 'Pf' or 'PF')")
        dims = f.readline().split()
        while dims and dims[0].startswith(b"#"):
            dims = f.readline().split()
        try:
            width, height = int(dims[0]), int(dims[1])
            scale = float(f.readline().strip())
        except (IndexError, ValueError) as exc:
            raise ValueError(f"{path}: malformed PFM size/scale lines") from exc
        channels = 3 if kind == b"PF" else 1
        dtype = "<f4" if scale < 0 else ">f4"
        data = np.frombuffer(f.read(), dtype=dtype)
    expected = width * height * channels
    if data.size < expected:
        raise ValueError(f"{path}: truncated PFM ({data.size} floats, expected {expected} "
                         f"for {width}x{height}x{channels})")
    data = data[:expected].reshape(height, width, channels) if channels == 3 else \
        data[:expected].reshape(height, width)
    return np.ascontiguousarray(data[::-1]).astype(np.float32, copy=False)


def write_pfm(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a (H, W) or (H, W, 3) array as little-endian PFM, atomically (temp file + rename)."""
    path = Path(path)
    array = np.asarray(array, dtype="<f4")
    if array.ndim == 3 and array.shape[2] == 3:
        kind = b"PF"
    elif array.ndim == 2:
        kind = b"Pf"
    else:
        raise ValueError(f"{path}: PFM holds (H, W) or (H, W, 3) arrays, got shape {array.shape}")
    height, width = array.shape[:2]
    with atomic_write(path) as f:
        f.write(kind + b"\n" + f"{width} {height}\n".encode() + b"-1.0\n")
        f.write(np.ascontiguousarray(array[::-1]).tobytes())
