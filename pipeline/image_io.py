"""Reading a view's image and ground-truth depth at the size the network sees.

Convention: arrays are row-major ``(H, W[, 3])`` with pixel (x, y) at ``[y, x]`` and integer
pixel centres. ``View.transform`` (``pipeline/scene/sizing.py``) is applied here: resize with
``cv2.INTER_AREA`` when shrinking (linear when enlarging), then crop. Depth maps are resized by
nearest neighbour on the same pixel-centre grid (source pixel ``floor((x + 0.5) / sx)``); 0 marks
an invalid depth, and non-finite or negative values read as 0. EXIF orientation is ignored, as
camera calibrations refer to the stored pixel grid.

Images are decoded whole and checked: a truncated or corrupt file (libjpeg's "premature end",
a PNG cut short) is an error naming the file, never a half-grey image. Every 8-bit or 16-bit
grayscale, RGB, RGBA or palette image works: it becomes 8-bit RGB (16 bits keep their high
byte, alpha is ignored, gray is replicated).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from pipeline.io.atomic import atomic_path, write_bytes_atomic
from pipeline.io.pfm import read_pfm
from pipeline.scene import ImageTransform, View


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_FRAMES = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""JPEG start-of-frame markers (baseline, progressive, lossless...; not DHT, JPG, DAC)."""


def _header_size(f) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame segment, read from the open
    binary file ``f``; None for anything else or a header that does not parse (PIL then
    reads it: 0.2 ms a file against a few microseconds here, 2 s of reading a 10,000-view
    scene)."""
    head = f.read(24)
    if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:2] != b"\xff\xd8":
        return None
    at = 2
    while True:   # marker segments: FF, the marker, a 2-byte length that counts itself
        f.seek(at)
        segment = f.read(9)
        if len(segment) < 4 or segment[0] != 0xFF:
            return None
        marker, length = segment[1], int.from_bytes(segment[2:4], "big")
        if marker in _JPEG_FRAMES:
            if len(segment) < 9:
                return None
            return int.from_bytes(segment[7:9], "big"), int.from_bytes(segment[5:7], "big")
        if marker == 0xFF:   # fill byte
            at += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:   # markers without a length
            at += 2
            continue
        if length < 2 or marker in (0xD9, 0xDA):   # end of image, or scan data before a frame
            return None
        at += 2 + length


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file from its header (no decoding): PNG and JPEG headers
    are read here, other formats by PIL."""
    try:
        with open(path, "rb") as f:
            size = _header_size(f)
        if size is not None and size[0] > 0 and size[1] > 0:
            return size
        with Image.open(path) as img:
            return img.size
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the image header ({exc})") from exc


def _expected_source_size(view: View) -> tuple[int, int]:
    return view.transform.source_size if view.transform is not None else (view.width, view.height)


def _crop(array: np.ndarray, transform: ImageTransform) -> np.ndarray:
    (ox, oy), (w, h) = transform.crop_origin, transform.size
    return array[oy:oy + h, ox:ox + w]


def decode_rgb(path: str | os.PathLike) -> np.ndarray:
    """The whole image file as (H, W, 3) uint8 RGB; ValueError naming the file when it is
    missing, not an image, truncated or corrupt, or of an unsupported pixel type."""
    try:
        with Image.open(path) as img:
            img.load()                   # decodes everything: truncation is an error here
            mode, pixels = img.mode, np.array(img)
            if mode == "P":
                pixels = np.asarray(img.convert("RGB"))
            elif mode == "CMYK":
                pixels = np.asarray(img.convert("RGB"))
    except FileNotFoundError:
        raise ValueError(f"{path}: image file does not exist") from None
    except (OSError, ValueError, SyntaxError) as exc:   # PIL's errors for truncated/corrupt data
        raise ValueError(f"{path}: the image is truncated or corrupt ({exc}); expected a "
                         "complete JPEG or PNG file") from exc
    if pixels.dtype == np.uint16 or mode.startswith("I;16"):
        pixels = (pixels.astype(np.uint16) >> 8).astype(np.uint8)
    if pixels.dtype != np.uint8 or pixels.ndim not in (2, 3):
        raise ValueError(f"{path}: pixel type {mode} is not supported; expected 8- or 16-bit "
                         "gray, RGB or RGBA")
    if pixels.ndim == 2:
        pixels = np.repeat(pixels[..., None], 3, axis=2)
    elif pixels.shape[2] in (2, 4):      # gray + alpha, RGB + alpha
        pixels = pixels[..., :1].repeat(3, axis=2) if pixels.shape[2] == 2 else pixels[..., :3]
    return np.ascontiguousarray(pixels)


def read_image(view: View) -> np.ndarray:
    """The view's image as (view.height, view.width, 3) uint8 RGB, transform applied."""
    path = Path(view.image_path)
    rgb = decode_rgb(path)
    expected = _expected_source_size(view)
    if (rgb.shape[1], rgb.shape[0]) != expected:
        raise ValueError(f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]} px, the camera of view "
                         f"{view.name} expects {expected[0]}x{expected[1]}")
    t = view.transform
    if t is not None and not t.is_identity:
        if t.resized_size != t.source_size:
            shrink = t.resized_size[0] * t.resized_size[1] < t.source_size[0] * t.source_size[1]
            rgb = cv2.resize(rgb, t.resized_size,
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        rgb = _crop(rgb, t)
    return np.ascontiguousarray(rgb)


def read_depth_gt(view: View) -> np.ndarray | None:
    """Ground-truth depth as (view.height, view.width) float32 (0 = invalid), or None if absent."""
    if view.depth_gt_path is None:
        return None
    path = Path(view.depth_gt_path)
    depth = read_pfm(path)
    if depth.ndim != 2:
        raise ValueError(f"{path}: ground-truth depth must have 1 channel, got shape {depth.shape}")
    expected = _expected_source_size(view)
    if (depth.shape[1], depth.shape[0]) != expected:
        raise ValueError(f"{path}: depth map is {depth.shape[1]}x{depth.shape[0]}, view "
                         f"{view.name} expects {expected[0]}x{expected[1]}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    t = view.transform
    if t is not None and not t.is_identity:
        (w0, h0), (wr, hr) = t.source_size, t.resized_size
        cols = np.minimum(np.floor((np.arange(wr) + 0.5) * (w0 / wr)).astype(np.int64), w0 - 1)
        rows = np.minimum(np.floor((np.arange(hr) + 0.5) * (h0 / hr)).astype(np.int64), h0 - 1)
        depth = _crop(depth[rows[:, None], cols[None, :]], t)
    return np.ascontiguousarray(depth)


def write_image(path: str | os.PathLike, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write (H, W, 3) uint8 RGB, atomically; the suffix picks the format. ValueError naming
    the file."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"{path}: expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if Path(path).suffix.lower() in (
        ".jpg", ".jpeg") else []
    with atomic_path(path) as tmp:  # keeps the suffix, from which OpenCV picks the format
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1]), params):
            raise ValueError(f"{path}: cannot write image")


def write_png(path: str | os.PathLike, image) -> None:
    """Write a uint8 image (H, W) gray, (H, W, 3) RGB or (H, W, 4) RGBA as PNG, atomically."""
    path = Path(path)
    image = np.asarray(image)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3
                                                           and image.shape[2] in (3, 4))):
        raise ValueError(f"{path}: expected a uint8 (H, W), (H, W, 3) or (H, W, 4) image, got "
                         f"{image.dtype} {image.shape}")
    if image.ndim == 3:
        code = cv2.COLOR_RGB2BGR if image.shape[2] == 3 else cv2.COLOR_RGBA2BGRA
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the image as PNG")
    write_bytes_atomic(path, encoded.tobytes())
