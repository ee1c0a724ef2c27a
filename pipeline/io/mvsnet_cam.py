"""MVSNet camera files (``cams/%08d_cam.txt``) and view lists (``pair.txt``).

Cam file layout::

    extrinsic
    <4x4 cam_from_world, 4 lines>

    intrinsic
    <3x3 K, 3 lines>

    DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]

Convention: K uses integer pixel centres; the extrinsic is world-to-camera with OpenCV axes.
With fewer than four depth numbers the far depth is ``DEPTH_MIN + DEPTH_INTERVAL * (DEPTH_NUM - 1)``,
DEPTH_NUM defaulting to 192 (MVSNet's DTU setting) when absent.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_DEPTH_NUM = 192


@dataclass(frozen=True, eq=False)
class MVSNetCam:
    """Contents of one cam file. ``depth_num`` and ``depth_max`` are derived when absent."""

    cam_from_world: np.ndarray
    K: np.ndarray
    depth_min: float | None
    depth_interval: float | None
    depth_num: int | None
    depth_max: float | None


def read_cam_file(path: str | os.PathLike) -> MVSNetCam:
    """Parse a cam file; ValueError naming the file and the field that is malformed."""
    path = Path(path)
    lines = [ln.strip() for ln in path.read_text().splitlines()]

    def find(keyword: str) -> int:
        for i, ln in enumerate(lines):
            if ln.lower() == keyword:
                return i
        raise ValueError(f"{path}: missing '{keyword}' line")

    def matrix(start: int, rows: int, cols: int, field: str) -> np.ndarray:
        try:
            values = [[float(v) for v in lines[start + r].split()] for r in range(rows)]
            out = np.array(values, dtype=np.float64)
        except (IndexError, ValueError) as exc:
            raise ValueError(f"{path}: field '{field}' must be {rows} lines of {cols} numbers") from exc
        if out.shape != (rows, cols):
            raise ValueError(f"{path}: field '{field}' must be {rows}x{cols}, got {out.shape}")
        return out

    ext_at, int_at = find("extrinsic"), find("intrinsic")
    cam_from_world = matrix(ext_at + 1, 4, 4, "extrinsic")
    K = matrix(int_at + 1, 3, 3, "intrinsic")
    depth_line = next((ln for ln in lines[int_at + 4:] if ln), "")
    try:
        numbers = [float(v) for v in depth_line.split()]
    except ValueError as exc:
        raise ValueError(f"{path}: depth line {depth_line!r} must hold 2-4 numbers "
                         "(DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]])") from exc
    if not numbers:
        return MVSNetCam(cam_from_world, K, None, None, None, None)
    if len(numbers) < 2 or len(numbers) > 4:
        raise ValueError(f"{path}: depth line {depth_line!r} must hold 2-4 numbers "
                         "(DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]])")
    depth_min, interval = numbers[0], numbers[1]
    depth_num = int(round(numbers[2])) if len(numbers) >= 3 else DEFAULT_DEPTH_NUM
    depth_max = numbers[3] if len(numbers) == 4 else depth_min + interval * (depth_num - 1)
    if not (depth_max > depth_min > 0):
        raise ValueError(f"{path}: depth range [{depth_min}, {depth_max}] must satisfy 0 < min < max")
    return MVSNetCam(cam_from_world, K, depth_min, interval, depth_num, depth_max)


def write_cam_file(path: str | os.PathLike, cam_from_world: np.ndarray, K: np.ndarray,
                   depth_min: float, depth_max: float, depth_num: int = 192) -> None:
    """Write a cam file with all four depth numbers (BlendedMVS style)."""
    interval = (depth_max - depth_min) / max(depth_num - 1, 1)
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.17g}" for v in row) for row in np.asarray(cam_from_world)]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.17g}" for v in row) for row in np.asarray(K)]
    rows += ["", f"{depth_min:.17g} {interval:.17g} {depth_num:d} {depth_max:.17g}", ""]
    Path(path).write_text("\n".join(rows))


def read_pair_file(path: str | os.PathLike) -> dict[int, list[tuple[int, float]]]:
    """Parse ``pair.txt`` into {ref view id: [(src view id, score), ...] best first}."""
    path = Path(path)
    tokens = path.read_text().split()
    try:
        count = int(tokens[0])
        pos, out = 1, {}
        for _ in range(count):
            ref, n = int(tokens[pos]), int(tokens[pos + 1])
            pos += 2
            pairs = [(int(tokens[pos + 2 * k]), float(tokens[pos + 2 * k + 1])) for k in range(n)]
            pos += 2 * n
            out[ref] = pairs
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{path}: malformed pair file (expected a view count, then per view "
                         "'REF' and 'N SRC SCORE ...' lines)") from exc
    return out


def write_pair_file(path: str | os.PathLike, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write ``pair.txt`` from {ref id: [(src id, score), ...]} in ascending ref order."""
    rows = [str(len(pairs))]
    for ref in sorted(pairs):
        rows.append(str(ref))
        srcs = pairs[ref]
        rows.append(" ".join([str(len(srcs))] + [f"{s} {score:.6g}" for s, score in srcs]))
    Path(path).write_text("\n".join(rows) + "\n")
