"""PLY point clouds with colours, normals and extra per-point attributes (written with numpy;
read with numpy in that layout, with open3d's tensor API in any other).

Layout written: binary little-endian; ``x y z`` double, ``nx ny nz`` float, ``red green blue``
uchar, then one scalar property per extra attribute in its own type (e.g. ``c_geo`` float,
``num_consistent`` int). Reading accepts any PLY open3d reads (COLMAP's ``fused.ply`` included);
positions come back as float64 whatever the file stores.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_write
from pipeline.io.ply_merge import PLY_DTYPES, PlyHeader, PlyLayoutError, read_ply_header

_STANDARD = ("positions", "colors", "normals")
_ATTRIBUTE_DTYPES = (np.float32, np.float64, np.int32, np.uint8, np.int8, np.int16, np.uint16,
                     np.uint32)


@dataclass(frozen=True, eq=False)
class PlyCloud:
    """Points and their per-point data.

    Fields: ``points`` (P, 3) float64; ``colors`` (P, 3) uint8 or None; ``normals`` (P, 3)
    float32 or None; ``attributes`` name -> (P,) array (e.g. ``c_geo``, ``num_consistent``).
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    attributes: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


_PLY_TYPES = {np.float32: "float", np.float64: "double", np.int32: "int", np.uint8: "uchar",
              np.int8: "char", np.int16: "short", np.uint16: "ushort", np.uint32: "uint"}


def write_ply(path: str | os.PathLike, cloud: PlyCloud) -> None:
    """Write ``cloud`` as a binary PLY, atomically (temp file + rename).

    The body is one numpy record array written in one go (the layout of the module doc, which
    is also what open3d writes); about 5x faster than open3d's writer for a million points.
    """
    path = Path(path)
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{path}: points must be (P, 3), got shape {points.shape}")
    count = len(points)
    columns = [(f"{axis}", points[:, i]) for i, axis in enumerate("xyz")]
    if cloud.normals is not None:
        normals = np.asarray(cloud.normals, dtype=np.float32)
        if normals.shape != (count, 3):
            raise ValueError(f"{path}: normals must be ({count}, 3), got {normals.shape}")
        columns += [(f"n{axis}", normals[:, i]) for i, axis in enumerate("xyz")]
    if cloud.colors is not None:
        colors = np.asarray(cloud.colors)
        if colors.shape != (count, 3) or colors.dtype != np.uint8:
            raise ValueError(f"{path}: colors must be ({count}, 3) uint8, got {colors.shape} "
                             f"{colors.dtype}")
        columns += [(channel, colors[:, i]) for i, channel in enumerate(("red", "green", "blue"))]
    for name, values in cloud.attributes.items():
        values = np.asarray(values)
        if name in _STANDARD or not name.isidentifier():
            raise ValueError(f"{path}: attribute name {name!r} is reserved or not an identifier")
        if values.shape != (count,) or values.dtype.type not in _ATTRIBUTE_DTYPES:
            raise ValueError(f"{path}: attribute {name!r} must be ({count},) of one of "
                             f"{[t.__name__ for t in _ATTRIBUTE_DTYPES]}, got {values.shape} "
                             f"{values.dtype}")
        columns.append((name, values))
    record = np.empty(count, dtype=[(name, values.dtype.newbyteorder("<"))
                                    for name, values in columns])
    for name, values in columns:
        record[name] = values
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {count}"]
    header += [f"property {_PLY_TYPES[values.dtype.type]} {name}" for name, values in columns]
    with atomic_write(path) as f:
        f.write(("\n".join(header + ["end_header"]) + "\n").encode())
        f.write(record.tobytes())


def read_ply(path: str | os.PathLike) -> PlyCloud:
    """Read a PLY point cloud; FileNotFoundError / ValueError naming the file.

    The layout ``write_ply`` writes (binary little-endian scalars: COLMAP's ``fused.ply`` too)
    is read with numpy, without importing open3d (about a second of a worker's first task);
    any other layout open3d reads."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such PLY file")
    with open(path, "rb") as f:
        if not f.read(4).startswith(b"ply"):
            raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    try:
        return _read_binary(path, read_ply_header(path))
    except PlyLayoutError:
        return _read_with_open3d(path)


def _read_binary(path: Path, header: PlyHeader) -> PlyCloud:
    names = [name for _, name in header.properties]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: a vertex property is listed twice ({names})")
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"{path}: no vertex positions could be read (is it a point-cloud PLY?)")
    record = np.fromfile(path, dtype=[(name, PLY_DTYPES[t]) for t, name in header.properties],
                         count=header.count, offset=header.body_offset)

    def stacked(fields, dtype):
        return np.stack([record[f] for f in fields], axis=1).astype(dtype) \
            if set(fields) <= set(names) else None

    colors = stacked(("red", "green", "blue"), np.float64)
    if colors is not None:
        rgb_types = {t for t, name in header.properties if name in ("red", "green", "blue")}
        colors = colors.astype(np.uint8) if rgb_types <= {"uchar", "uint8"} else \
            _float_colours_u8(colors)
    taken = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"}
    return PlyCloud(points=stacked(("x", "y", "z"), np.float64), colors=colors,
                    normals=stacked(("nx", "ny", "nz"), np.float32),
                    attributes={name: record[name].copy() for name in names if name not in taken})


def _float_colours_u8(colors: np.ndarray) -> np.ndarray:
    """Float colours in [0, 1] as uint8."""
    return np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)


def _read_with_open3d(path: Path) -> PlyCloud:
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        raise ValueError(f"{path}: no vertex positions could be read (is it a point-cloud PLY?)")
    points = pcd.point.positions.numpy().astype(np.float64)
    colors = pcd.point.colors.numpy() if "colors" in pcd.point else None
    if colors is not None and colors.dtype != np.uint8:
        colors = _float_colours_u8(colors)
    normals = pcd.point.normals.numpy().astype(np.float32) if "normals" in pcd.point else None
    attributes = {name: pcd.point[name].numpy().reshape(-1) for name in pcd.point
                  if name not in _STANDARD}
    return PlyCloud(points=points, colors=colors, normals=normals, attributes=attributes)
