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

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.atomic import write_text_atomic

DEFAULT_DEPTH_NUM = 192
_ATOL, _RTOL = 1e-8, 1e-5
"""``np.allclose``'s tolerances: a camera's fixed entries (the extrinsic's last row, K's)."""
_ROTATION_TOLERANCE = 1e-3
"""Largest ``|R^T R - I|`` entry of an extrinsic's rotation."""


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
        finite = np.isfinite(out)
        if not finite.all():
            r, c = np.argwhere(~finite)[0]
            raise ValueError(f"{path} line {start + r + 1}: field '{field}' holds {out[r, c]}; "
                             "expected finite numbers")
        return out

    ext_at, int_at = find("extrinsic"), find("intrinsic")
    cam_from_world = matrix(ext_at + 1, 4, 4, "extrinsic")
    K = matrix(int_at + 1, 3, 3, "intrinsic")
    check_camera(K, cam_from_world, f"{path}", extrinsic_line=ext_at + 2, intrinsic_line=int_at + 2)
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
    if not all(np.isfinite(numbers)):
        raise ValueError(f"{path}: depth line {depth_line!r} holds a non-finite number")
    depth_min, interval = numbers[0], numbers[1]
    depth_num = int(round(numbers[2])) if len(numbers) >= 3 else DEFAULT_DEPTH_NUM
    depth_max = numbers[3] if len(numbers) == 4 else depth_min + interval * (depth_num - 1)
    if not (depth_max > depth_min > 0):
        raise ValueError(f"{path}: depth range [{depth_min}, {depth_max}] must satisfy 0 < min < max")
    return MVSNetCam(cam_from_world, K, depth_min, interval, depth_num, depth_max)


def _canonical_numbers(path: Path) -> list[float] | None:
    """The 16 extrinsic, 9 intrinsic and 2-4 depth numbers of a cam file laid out as
    ``write_cam_file`` writes it (keywords on lines 1 and 7, the depth line 12), else None."""
    with open(path, "rb") as f:
        data = f.read()
    try:
        lines = data.decode().splitlines()
    except UnicodeDecodeError:
        return None
    if len(lines) < 12 or lines[0].strip().lower() != "extrinsic" or \
            lines[6].strip().lower() != "intrinsic" or lines[5].strip() or lines[10].strip():
        return None
    try:
        rows = [[float(v) for v in lines[k].split()] for k in (1, 2, 3, 4, 7, 8, 9, 11)]
    except ValueError:
        return None
    if any(len(r) != (4 if k < 4 else 3) for k, r in enumerate(rows[:7])) or \
            not 2 <= len(rows[7]) <= 4 or any(ln.strip() for ln in lines[12:]):
        return None
    return [v for r in rows for v in r]


def read_cam_files(paths: list[str | os.PathLike]) -> list[MVSNetCam]:
    """``read_cam_file`` of each path, with the checks made on all the cameras at once (10,000
    cam files in a third of the time: the start of a large run reads them all). A file that
    fails a check, or is not laid out as ``write_cam_file`` writes it, is read by
    ``read_cam_file``, which names what is wrong."""
    paths = [Path(p) for p in paths]
    parsed = [_canonical_numbers(p) for p in paths]
    fast = [i for i, numbers in enumerate(parsed) if numbers is not None]
    out: list[MVSNetCam | None] = [None] * len(paths)
    if fast:
        depth = np.full((len(fast), 4), np.nan)
        for row, i in enumerate(fast):
            depth[row, :len(parsed[i]) - 25] = parsed[i][25:]
        head = np.array([parsed[i][:25] for i in fast], dtype=np.float64)
        ext, K = head[:, :16].reshape(-1, 4, 4), head[:, 16:].reshape(-1, 3, 3)
        n_depth = np.array([len(parsed[i]) - 25 for i in fast])
        depth_num = np.where(n_depth >= 3, np.round(np.nan_to_num(depth[:, 2])),
                             DEFAULT_DEPTH_NUM)
        depth_max = np.where(n_depth == 4, depth[:, 3],
                             depth[:, 0] + depth[:, 1] * (depth_num - 1))
        R = ext[:, :3, :3]
        orthonormal = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        last = np.array([0.0, 0.0, 0.0, 1.0])
        good = (np.isfinite(head).all(axis=1)
                & np.isfinite(depth[:, :2]).all(axis=1)
                & ((n_depth < 3) | np.isfinite(depth[:, 2]))
                & ((n_depth < 4) | np.isfinite(depth[:, 3]))
                & (np.abs(ext[:, 3] - last) <= _ATOL + _RTOL * np.abs(last)).all(axis=1)
                & (orthonormal <= _ROTATION_TOLERANCE) & (np.linalg.det(R) >= 0)
                & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & (K[:, 1, 0] == 0)
                & (np.abs(K[:, 2] - last[1:]) <= _ATOL + _RTOL * np.abs(last[1:])).all(axis=1)
                & (depth_max > depth[:, 0]) & (depth[:, 0] > 0))
        for row, i in enumerate(fast):
            if good[row]:
                out[i] = MVSNetCam(ext[row], K[row], float(depth[row, 0]),
                                   float(depth[row, 1]), int(depth_num[row]),
                                   float(depth_max[row]))
    return [cam if cam is not None else read_cam_file(p) for cam, p in zip(out, paths)]


def _close(row: np.ndarray, expected: tuple[float, ...]) -> bool:
    """``np.allclose(row, expected)`` (its tolerances) on a few numbers, without its cost
    (it was a third of reading a cam file: 10,000 views read in seconds)."""
    return all(abs(a - b) <= _ATOL + _RTOL * abs(b) for a, b in zip(row.tolist(), expected))


def check_camera(K: np.ndarray, cam_from_world: np.ndarray, where: str,
                 extrinsic_line: int | None = None, intrinsic_line: int | None = None) -> None:
    """ValueError naming ``where`` (and the line) unless K is a pinhole intrinsic matrix with
    positive focal lengths and cam_from_world a rigid transform (rotation, translation, last row
    0 0 0 1). Finite values are assumed (checked by the readers)."""
    ext = f"{where} line {extrinsic_line}" if extrinsic_line else where
    intr = f"{where} line {intrinsic_line}" if intrinsic_line else where
    if not _close(cam_from_world[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError(f"{ext}: extrinsic's last row is {cam_from_world[3].tolist()}; expected "
                         "0 0 0 1 (a 4x4 world-to-camera transform)")
    R = cam_from_world[:3, :3]
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    if error > _ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise ValueError(f"{ext}: extrinsic's rotation is not a rotation matrix (|R^T R - I| = "
                         f"{error:.3g}, det {np.linalg.det(R):.3g}); expected an orthonormal 3x3 "
                         "block with determinant +1")
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{intr}: intrinsic's focal lengths are fx = {fx:g}, fy = {fy:g}; "
                         "expected both > 0 (pixels)")
    if not _close(K[2], (0.0, 0.0, 1.0)) or K[1, 0] != 0:
        raise ValueError(f"{intr}: intrinsic's rows are {K.tolist()}; expected "
                         "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]")


def write_cam_file(path: str | os.PathLike, cam_from_world: np.ndarray, K: np.ndarray,
                   depth_min: float, depth_max: float, depth_num: int = 192) -> None:
    """Write a cam file with all four depth numbers (BlendedMVS style), atomically."""
    interval = (depth_max - depth_min) / max(depth_num - 1, 1)
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.17g}" for v in row) for row in np.asarray(cam_from_world)]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.17g}" for v in row) for row in np.asarray(K)]
    rows += ["", f"{depth_min:.17g} {interval:.17g} {depth_num:d} {depth_max:.17g}", ""]
    write_text_atomic(path, "\n".join(rows))


def read_pair_file(path: str | os.PathLike) -> dict[int, list[tuple[int, float]]]:
    """Parse ``pair.txt`` into {ref view id: [(src view id, score), ...] best first}.

    ValueError naming the entry for a view listed twice, a view listing itself or a source
    twice, or a non-finite score."""
    path = Path(path)
    tokens = path.read_text().split()
    entries = []
    try:
        count = int(tokens[0])
        pos = 1
        for _ in range(count):
            ref, n = int(tokens[pos]), int(tokens[pos + 1])
            pos += 2
            pairs = [(int(tokens[pos + 2 * k]), float(tokens[pos + 2 * k + 1])) for k in range(n)]
            pos += 2 * n
            entries.append((ref, pairs))
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{path}: malformed pair file (expected a view count, then per view "
                         "'REF' and 'N SRC SCORE ...' lines)") from exc
    out = {}
    for ref, pairs in entries:
        _check_pair_entry(path, ref, pairs, out)
        out[ref] = pairs
    return out


def _check_pair_entry(path: Path, ref: int, pairs: list[tuple[int, float]], earlier: dict) -> None:
    if ref in earlier:
        raise ValueError(f"{path}: view {ref} has two entries; expected one per view")
    sources = [s for s, _ in pairs]
    if ref in sources:
        raise ValueError(f"{path}: the entry of view {ref} lists view {ref} itself as a source; "
                         "expected other views")
    if len(set(sources)) != len(sources):
        twice = sorted({s for s in sources if sources.count(s) > 1})
        raise ValueError(f"{path}: the entry of view {ref} lists source view {twice[0]} twice; "
                         "expected each source once")
    if not all(math.isfinite(score) for _, score in pairs):
        raise ValueError(f"{path}: the entry of view {ref} has a non-finite score")


def write_pair_file(path: str | os.PathLike, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write ``pair.txt`` from {ref id: [(src id, score), ...]} in ascending ref order,
    atomically."""
    rows = [str(len(pairs))]
    for ref in sorted(pairs):
        rows.append(str(ref))
        srcs = pairs[ref]
        rows.append(" ".join([str(len(srcs))] + [f"{s} {score:.6g}" for s, score in srcs]))
    write_text_atomic(path, "\n".join(rows) + "\n")
