"""Streaming merge of binary PLY point clouds with one layout (the merge stage).

Only the header of each input is parsed; vertex bodies are copied in blocks, so merging needs
a bounded amount of memory whatever the total size. Inputs are what ``pipeline.io.ply.write_ply``
writes: ``format binary_little_endian 1.0``, one ``vertex`` element of scalar properties.
Inputs with vertices must have the same properties in the same order; inputs with none are
skipped (their header may list the properties in another order). The output is written to a
temporary file next to it and renamed into place.

Without keys the inputs are concatenated in order. With keys (one int64 per vertex, ascending
within each input, unique over all of them) the output holds every vertex in key order: a
k-way merge, so the result does not depend on how the vertices were split among the inputs.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_write

PLY_DTYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2",
              "int16": "<i2", "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4",
              "uint": "<u4", "uint32": "<u4", "float": "<f4", "float32": "<f4",
              "double": "<f8", "float64": "<f8"}
"""PLY scalar property type -> the little-endian numpy dtype of its values."""
_SIZES = {name: np.dtype(dtype).itemsize for name, dtype in PLY_DTYPES.items()}
_MAX_HEADER_BYTES = 1 << 16


class PlyLayoutError(ValueError):
    """A readable PLY in a layout other than the one above (ASCII or big-endian, list
    properties, faces): ``pipeline.io.ply.read_ply`` hands those to open3d."""


@dataclass(frozen=True)
class PlyHeader:
    """What the merge needs of a PLY header.

    Fields: ``count`` vertices; ``properties`` ((type, name), ...) in file order;
    ``body_offset`` bytes before the first vertex; ``vertex_bytes`` bytes per vertex.
    """

    count: int
    properties: tuple[tuple[str, str], ...]
    body_offset: int
    vertex_bytes: int


def read_ply_header(path: str | os.PathLike) -> PlyHeader:
    """Parse the header of a binary little-endian point-cloud PLY; ValueError naming the file
    (``PlyLayoutError`` when the file is a PLY of another layout)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(_MAX_HEADER_BYTES)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file with a header under {_MAX_HEADER_BYTES} bytes")
    lines = head[:end].decode("ascii", errors="replace").splitlines()[1:]
    count, properties, elements, fmt = None, [], [], None
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = " ".join(words[1:])
        elif words[0] == "element":
            elements.append(words[1])
            if words[1] == "vertex":
                count = int(words[2])
            elif int(words[2]) != 0:
                raise PlyLayoutError(f"{path}: element {words[1]!r} is not supported (point clouds only)")
        elif words[0] == "property":
            if elements[-1:] != ["vertex"]:
                continue
            if words[1] == "list" or words[1] not in _SIZES:
                raise PlyLayoutError(f"{path}: property {' '.join(words[1:])!r} is not a scalar")
            properties.append((words[1], words[2]))
    if fmt != "binary_little_endian 1.0":
        raise PlyLayoutError(f"{path}: format {fmt!r}; only binary_little_endian 1.0 can be merged")
    if count is None:
        raise ValueError(f"{path}: no vertex element")
    header = PlyHeader(count, tuple(properties), end + len(b"end_header\n"),
                       sum(_SIZES[t] for t, _ in properties))
    expected = header.body_offset + count * header.vertex_bytes
    if path.stat().st_size != expected:
        raise ValueError(f"{path}: {path.stat().st_size} bytes, but its header promises {expected} "
                         f"({count} vertices of {header.vertex_bytes} bytes): truncated or damaged")
    return header


def _header_bytes(count: int, properties: Sequence[tuple[str, str]], comment: str) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"comment {comment}",
             f"element vertex {count}"]
    lines += [f"property {t} {name}" for t, name in properties]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def merge_ply_files(paths: Sequence[str | os.PathLike], out_path: str | os.PathLike,
                    comment: str = "merged by d2hc", block_bytes: int = 1 << 24,
                    keys: Sequence[np.ndarray] | None = None) -> int:
    """Merge the vertices of ``paths`` into ``out_path``; returns the count.

    ``keys``: None = concatenate in the order of ``paths``; else per input a (count,) int64
    array (a memory map is fine), ascending: the output is in key order. With no input holding
    vertices, the output holds none, with the first input's properties (x, y, z doubles when
    there is no input).
    """
    out_path = Path(out_path)
    headers = [(Path(p), read_ply_header(p)) for p in paths]
    if keys is not None:
        if len(keys) != len(headers):
            raise ValueError(f"merge_ply_files: {len(keys)} key arrays for {len(headers)} files")
        for (p, h), k in zip(headers, keys):
            if k.shape != (h.count,):
                raise ValueError(f"{p}: {h.count} vertices but {k.shape[0]} keys")
    filled = [(i, p, h) for i, (p, h) in enumerate(headers) if h.count > 0]
    if filled:
        properties = filled[0][2].properties
        for _, p, h in filled[1:]:
            if h.properties != properties:
                raise ValueError(f"{p}: properties {h.properties} differ from those of "
                                 f"{filled[0][1]} {properties}; cannot merge")
    else:
        properties = headers[0][1].properties if headers else (
            ("double", "x"), ("double", "y"), ("double", "z"))
    total = sum(h.count for _, _, h in filled)
    with atomic_write(out_path) as out:
        out.write(_header_bytes(total, properties, comment))
        if keys is None:
            for _, p, h in filled:
                with open(p, "rb") as f:
                    f.seek(h.body_offset)
                    shutil.copyfileobj(f, out, block_bytes)
        elif filled:
            _merge_by_key([(p, h, keys[i]) for i, p, h in filled], out, block_bytes)
    return total


def _merge_by_key(inputs: list[tuple[Path, PlyHeader, np.ndarray]], out, block_bytes: int) -> None:
    """Write the vertices of ``inputs`` in key order, a round at a time: each round reads a
    window of up to ``rows`` vertices per input, takes from every window the vertices whose key
    is at most the smallest window-last key (so the input that set it drains its window), sorts
    them by key and writes them. Memory: about ``block_bytes`` of windows. Each key is checked
    against the one before it once, when a window first reaches it."""
    vertex_bytes = inputs[0][1].vertex_bytes
    rows = max(256, block_bytes // (vertex_bytes * len(inputs)))
    row = np.dtype((np.void, vertex_bytes))
    files = [open(p, "rb") for p, _, _ in inputs]
    try:
        cursor = [0] * len(inputs)
        checked = [0] * len(inputs)          # keys[:checked] are known to ascend
        while True:
            live = [i for i, (_, h, _) in enumerate(inputs) if cursor[i] < h.count]
            if not live:
                return
            ends = {i: min(cursor[i] + rows, inputs[i][1].count) for i in live}
            cut = min(int(inputs[i][2][ends[i] - 1]) for i in live)
            picked_keys, picked_rows = [], []
            for i in live:
                keys = inputs[i][2]
                fresh = np.asarray(keys[max(cursor[i], checked[i] - 1):ends[i]])
                if (np.diff(fresh) <= 0).any():
                    raise ValueError(f"{inputs[i][0]}: its merge keys are not strictly "
                                     "ascending; expected them in the order of its vertices")
                checked[i] = ends[i]
                window = np.asarray(keys[cursor[i]:ends[i]])
                take = int(np.searchsorted(window, cut, side="right"))
                if take == 0:
                    continue
                header = inputs[i][1]
                files[i].seek(header.body_offset + cursor[i] * vertex_bytes)
                data = files[i].read(take * vertex_bytes)
                picked_rows.append(np.frombuffer(data, dtype=row))
                picked_keys.append(window[:take])
                cursor[i] += take
            order = np.argsort(np.concatenate(picked_keys), kind="stable")
            out.write(np.concatenate(picked_rows)[order].tobytes())
    finally:
        for f in files:
            f.close()
