"""The LAS 1.4 / LAZ point-cloud product: the merged PLY streamed into point format 7.

What goes where (point format 7):
- ``x y z`` -> the int32 ``X Y Z`` of the layout's scale and offset (see Convention);
- ``red green blue`` (uchar) -> 16-bit RGB as ``v * 257`` (0 -> 0, 255 -> 65535); read back
  as ``RGB >> 8``, which returns ``v`` exactly. A cloud without colours gets RGB 0;
- ``view`` (the index of the point's reference view) -> ``point_source_id`` (uint16). When a
  view index can be >= 65535 (decided from the largest view known when the layout is made),
  ``point_source_id`` holds ``min(view, 65535)`` and an extra-bytes dimension ``view`` (uint32)
  holds every point's full index; 65535 in ``point_source_id`` then means "see ``view``";
- every other scalar property (``c_geo`` float32, ``num_consistent`` int32, ...) -> an
  extra-bytes dimension of the same name and type, so its values come back exactly;
- normals ``nx ny nz`` are not written: they are world-frame directions, which ``to_product``
  (any map of points, a CRS transform included) does not carry. The PLY keeps them;
- ``return_number = number_of_returns = 1`` (LAS has no return 0); other fields 0.

The CRS, when given, goes into an OGC WKT VLR (LASF_Projection 2112) with the global encoding
WKT bit set, as LAS 1.4 requires for point formats 6-10. It is written as WKT1 (OGC 12-063, the
WKT the LAS 1.4 specification names and what PDAL and LAStools read), or as WKT2:2019 for a
CRS that WKT1 cannot express. No GeoTIFF keys are written (format 7 does not use them).

Convention: coordinates are product coordinates, what ``to_product`` makes of world points
(a ground frame, or the scene's projected CRS with X east, Y north, Z up), in scene units
(metres for a CRS). A file stores ``X = round((x - offset) / scale)`` per axis (the LAS rule);
here one scale serves all three axes (the product's resolution, 1 mm unless the extent needs
more) and each offset is a multiple of 1000 units at or below the axis minimum, so UTM
coordinates keep their millimetres and the offsets read as round numbers.

Writing goes chunk by chunk (memory: one chunk's arrays, whatever the point count) into a hidden
temporary sibling renamed over the target only when the whole file is written
(``pipeline.io.atomic``): an interrupted write never leaves a partial file under the final name.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
from laspy.vlrs.known import WktCoordinateSystemVlr

from pipeline.io.atomic import atomic_write
from pipeline.io.ply_merge import PlyHeader, read_ply_header

POINT_FORMAT = 7
VERSION = "1.4"
SOURCE_ID_OVERFLOW = 65535
"""``point_source_id`` of a point whose view index does not fit in it (see ``view``)."""
OFFSET_STEP = 1000.0
"""Offsets are multiples of this many scene units."""
FRAME_VLR_USER, FRAME_VLR_RECORD = "d2hc", 1
"""The VLR holding the product frame (``LasLayout.frame_json``)."""

_INT32_MAX = np.iinfo(np.int32).max
_INT32_MIN = np.iinfo(np.int32).min
_EXTRA_TYPES = ("int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
                "float32", "float64")
_STANDARD_DIMS = frozenset(name.lower()
                           for name in laspy.PointFormat(POINT_FORMAT).dimension_names)
_PLY_NUMPY = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2",
              "int16": "<i2", "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4",
              "uint": "<u4", "uint32": "<u4", "float": "<f4", "float32": "<f4", "double": "<f8",
              "float64": "<f8"}
_COLOURS = ("red", "green", "blue")
_NORMALS = ("nx", "ny", "nz")


@dataclass(frozen=True)
class LasLayout:
    """How a LAS/LAZ product stores its points (made by ``las_layout``)."""

    scale: tuple[float, float, float]
    """(3,) coordinate step per axis, in scene units: ``X = round((x - offset) / scale)``."""
    offset: tuple[float, float, float]
    """(3,) subtracted before quantising, in scene units."""
    extra_dims: tuple[tuple[str, str], ...] = ()
    """(name, numpy type name) of each extra-bytes dimension, e.g. ("c_geo", "float32")."""
    crs_wkt: str | None = None
    """WKT written into the file's WKT VLR, as given; None = no CRS written."""
    view_overflow: bool = False
    """Some view index is >= 65535: ``point_source_id`` holds at most 65535 and an extra
    ``view`` uint32 dimension holds each point's full view index."""
    frame_json: str | None = None
    """How the coordinates relate to the scene (d2hc's product frame as JSON), written into a
    VLR of user id "d2hc", record 1; None = none written."""

    def __post_init__(self) -> None:
        for name, values in (("scale", self.scale), ("offset", self.offset)):
            if len(values) != 3 or not all(math.isfinite(v) for v in values):
                raise ValueError(f"LasLayout.{name}: expected 3 finite numbers, got {values}")
        if min(self.scale) <= 0:
            raise ValueError(f"LasLayout.scale: must be positive, got {self.scale}")
        for name, type_name in self.extra_dims:
            if name.lower() in _STANDARD_DIMS or name == "view":
                raise ValueError(f"LasLayout.extra_dims: {name!r} is a point format "
                                 f"{POINT_FORMAT} field or reserved for the view index")
            if not name.isascii() or not 0 < len(name) <= 32:
                raise ValueError(f"LasLayout.extra_dims: {name!r} must be 1-32 ASCII characters")
            if type_name not in _EXTRA_TYPES:
                raise ValueError(f"LasLayout.extra_dims: {name!r} has type {type_name!r}; "
                                 f"expected one of {_EXTRA_TYPES}")


ExtraDims = Mapping[str, np.dtype | str] | Sequence[tuple[str, np.dtype | str]]
"""Extra-bytes dimensions in record order: name -> numpy type, or (name, type) pairs."""


def las_layout(bounds_min: Sequence[float], bounds_max: Sequence[float],
               extra_dims: ExtraDims = (),
               crs_wkt: str | None = None, resolution_m: float = 0.001,
               max_view: int = 0) -> LasLayout:
    """The layout of a product whose points lie in ``[bounds_min, bounds_max]`` ((3,) each).

    Offset: ``bounds_min`` rounded down to a multiple of 1000 units, per axis. Scale, one for all
    axes: ``resolution_m``, times the smallest power of 10 for which every axis's
    ``(bounds_max - offset) / scale`` fits in int32 (1 mm up to about 2146 km of extent).
    ``extra_dims``: name -> type of the extra-bytes dimensions, in record order.
    ``crs_wkt``: WKT (or anything pyproj reads, e.g. "EPSG:32632"); None = no CRS.
    ``max_view``: the largest view index to be written (>= 65535 adds the ``view`` dimension).
    ValueError on non-finite or reversed bounds and on a CRS pyproj does not read.
    """
    lo = np.asarray(bounds_min, dtype=np.float64)
    hi = np.asarray(bounds_max, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"las_layout: bounds must be (3,) each, got {lo.shape} and {hi.shape}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(f"las_layout: bounds must be finite, got min {lo} max {hi}")
    if (hi < lo).any():
        raise ValueError(f"las_layout: bounds_max {hi} is below bounds_min {lo}")
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"las_layout: resolution_m must be positive, got {resolution_m}")
    if max_view < 0:
        raise ValueError(f"las_layout: max_view must be >= 0, got {max_view}")
    offset = np.floor(lo / OFFSET_STEP) * OFFSET_STEP
    span = float((hi - offset).max())
    power = 0
    while span / (resolution_m * 10.0 ** power) > _INT32_MAX - 1:
        power += 1
    scale = resolution_m * 10.0 ** power
    pairs = extra_dims.items() if isinstance(extra_dims, Mapping) else extra_dims
    return LasLayout(scale=(scale,) * 3, offset=tuple(float(v) for v in offset),
                     extra_dims=tuple((str(name), np.dtype(t).name) for name, t in pairs),
                     crs_wkt=None if crs_wkt is None else _las_wkt(crs_wkt),
                     view_overflow=max_view >= SOURCE_ID_OVERFLOW)


def _las_wkt(crs: str) -> str:
    """WKT1 of ``crs`` (WKT2:2019 when WKT1 cannot express it); ValueError if unreadable."""
    import pyproj

    try:
        parsed = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise ValueError(f"las_layout: crs_wkt {crs[:80]!r} is not a CRS pyproj reads "
                         f"({exc})") from exc
    try:
        wkt = parsed.to_wkt("WKT1_GDAL")
    except pyproj.exceptions.CRSError:
        wkt = None
    return wkt or parsed.to_wkt()


def _compressed(path: Path) -> bool:
    """True for ``.laz``, False for ``.las``; ValueError naming the file otherwise."""
    suffix = path.suffix.lower()
    if suffix not in (".las", ".laz"):
        raise ValueError(f"{path}: expected a .las or .laz file name, got suffix {suffix!r}")
    return suffix == ".laz"


def _las_header(layout: LasLayout) -> laspy.LasHeader:
    header = laspy.LasHeader(version=VERSION, point_format=POINT_FORMAT)
    header.scales = np.array(layout.scale)
    header.offsets = np.array(layout.offset)
    header.generating_software = "d2hc"
    # without a CRS the coordinates are the scene's local ground frame: say so where LAS
    # readers show it (lasinfo, CloudCompare's header view)
    header.system_identifier = "d2hc" if layout.crs_wkt is not None else "d2hc local ground frame"
    if layout.frame_json is not None:
        header.vlrs.append(laspy.VLR(user_id=FRAME_VLR_USER, record_id=FRAME_VLR_RECORD,
                                     description="d2hc product frame (JSON)",
                                     record_data=layout.frame_json.encode()))
    dims = [laspy.ExtraBytesParams(name, type_name) for name, type_name in layout.extra_dims]
    if layout.view_overflow:
        dims.append(laspy.ExtraBytesParams("view", "uint32", description="full view index"))
    if dims:
        header.add_extra_dims(dims)
    if layout.crs_wkt is not None:
        header.vlrs.append(WktCoordinateSystemVlr(layout.crs_wkt))
        header.global_encoding.wkt = True
    return header


def _set_extra_ranges(header: laspy.LasHeader, ranges: Mapping[str, tuple]) -> None:
    """Write the (min, max) (numpy scalars of the dimension's type) of each extra dimension
    into its Extra Bytes descriptor.

    laspy 2.7 fills them from one point per chunk for one-element dimensions (laspy issue
    #346), so they are set here from the whole data; a dimension without points (an empty
    file) gets its min/max flags cleared instead of laspy's sentinel values. The values are
    stored in the descriptor's 64-bit type (int64, uint64 or double), as LAS 1.4 says.
    """
    wide = {"i": np.int64, "u": np.uint64, "f": np.float64}
    for vlr in header.vlrs.get("ExtraBytesVlr"):
        for struct in vlr.extra_bytes_structs:
            if struct.format_name() not in ranges:
                struct.options &= ~(struct.MIN_BIT_MASK | struct.MAX_BIT_MASK)
                continue
            for field, value in zip(("_min", "_max"), ranges[struct.format_name()]):
                np.frombuffer(getattr(struct, field), dtype=wide[value.dtype.kind])[0] = value


@contextlib.contextmanager
def _staged_writer(path: Path, layout: LasLayout,
                   finish: Callable[[laspy.LasHeader], None]) -> Iterator[laspy.LasWriter]:
    """A laspy writer on a temporary sibling of ``path``, renamed over it on success; after
    the last point ``finish`` may edit the header that ``close`` writes."""
    compress = _compressed(path)
    with atomic_write(path) as f:
        las = laspy.LasWriter(f, _las_header(layout), do_compress=compress,
                              laz_backend=laspy.LazBackend.LazrsParallel if compress else None,
                              closefd=False)
        yield las
        finish(las.header)
        las.close()   # final header: point count, min/max; not reached after an error


class LasWriter:
    """Writes a LAS (``.las``) or LAZ (``.laz``, lazrs) product chunk by chunk, atomically.

    ``with LasWriter(path, layout) as w: w.write(points, colors, view, extra)`` per chunk; the
    file appears under ``path`` when the block ends without an error, and not at all otherwise.
    ``count``: points written so far. Memory: the arrays of one chunk.
    """

    def __init__(self, path: str | os.PathLike, layout: LasLayout):
        self.path = Path(path)
        self.layout = layout
        self.count = 0
        _compressed(self.path)
        self._staged: contextlib.AbstractContextManager | None = None
        self._las: laspy.LasWriter | None = None
        self._ranges: dict[str, tuple] = {}     # extra dimension -> (min, max) so far

    def __enter__(self) -> LasWriter:
        if self._staged is not None:
            raise RuntimeError(f"{self.path}: this LasWriter is already open")
        self._staged = _staged_writer(self.path, self.layout,
                                      lambda header: _set_extra_ranges(header, self._ranges))
        self._las = self._staged.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        staged, self._staged, self._las = self._staged, None, None
        return bool(staged.__exit__(exc_type, exc, tb))

    def write(self, points: np.ndarray, colors: np.ndarray | None = None,
              view: np.ndarray | None = None,
              extra: Mapping[str, np.ndarray] | None = None) -> None:
        """Append a chunk of N points.

        ``points``: (N, 3) product coordinates within the layout's range; ``colors``: (N, 3)
        uint8 or None (RGB 0); ``view``: (N,) non-negative integers or None (0); ``extra``:
        name -> (N,) for exactly the layout's extra dimensions, of types that cast to theirs
        without loss. ValueError naming the file when a chunk disagrees with the layout.
        """
        if self._las is None:
            raise RuntimeError(f"{self.path}: write() outside 'with LasWriter(...)'")
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"{self.path}: points must be (N, 3), got shape {points.shape}")
        n = len(points)
        if n == 0:
            return
        record = laspy.ScaleAwarePointRecord.zeros(n, header=self._las.header)
        for axis, name in enumerate("XYZ"):
            record[name] = self._quantised(points[:, axis], axis)
        record["return_number"] = np.ones(n, np.uint8)
        record["number_of_returns"] = np.ones(n, np.uint8)
        if colors is not None:
            colors = np.asarray(colors)
            if colors.shape != (n, 3) or colors.dtype != np.uint8:
                raise ValueError(f"{self.path}: colors must be ({n}, 3) uint8, got "
                                 f"{colors.shape} {colors.dtype}")
            for channel, name in enumerate(_COLOURS):
                record[name] = colors[:, channel].astype(np.uint16) * 257
        if view is not None:
            view = self._checked_view(np.asarray(view), n)
            record["point_source_id"] = np.minimum(view, SOURCE_ID_OVERFLOW).astype(np.uint16)
            if self.layout.view_overflow:
                record["view"] = view.astype(np.uint32)
                self._grow_range("view", record["view"])
        elif self.layout.view_overflow:
            raise ValueError(f"{self.path}: the layout has a 'view' dimension; pass view=")
        self._fill_extra(record, extra or {}, n)
        self._las.write_points(record)
        self.count += n

    def _quantised(self, values: np.ndarray, axis: int) -> np.ndarray:
        q = np.round((values - self.layout.offset[axis]) / self.layout.scale[axis])
        if not np.isfinite(q).all() or q.min() < _INT32_MIN or q.max() > _INT32_MAX:
            raise ValueError(f"{self.path}: {'xyz'[axis]} values in [{values.min()}, "
                             f"{values.max()}] are non-finite or outside what offset "
                             f"{self.layout.offset[axis]} and scale {self.layout.scale[axis]} "
                             "can store; the layout's bounds did not cover them")
        return q.astype(np.int32)

    def _checked_view(self, view: np.ndarray, n: int) -> np.ndarray:
        if view.shape != (n,) or view.dtype.kind not in "iu":
            raise ValueError(f"{self.path}: view must be ({n},) integers, got {view.shape} "
                             f"{view.dtype}")
        if view.min() < 0:
            raise ValueError(f"{self.path}: negative view index {view.min()}")
        if view.max() >= SOURCE_ID_OVERFLOW and not self.layout.view_overflow:
            raise ValueError(f"{self.path}: view index {view.max()} does not fit in "
                             "point_source_id; make the layout with max_view covering it")
        return view

    def _fill_extra(self, record, extra: Mapping[str, np.ndarray], n: int) -> None:
        names = [name for name, _ in self.layout.extra_dims]
        if sorted(extra) != sorted(names):
            raise ValueError(f"{self.path}: extra dimensions {sorted(extra)} given, the layout "
                             f"has {sorted(names)}")
        for name, type_name in self.layout.extra_dims:
            values = np.asarray(extra[name])
            if values.shape != (n,) or not np.can_cast(values.dtype, type_name, "safe"):
                raise ValueError(f"{self.path}: extra dimension {name!r} must be ({n},) of a "
                                 f"type that casts to {type_name} exactly, got {values.shape} "
                                 f"{values.dtype}")
            values = values.astype(type_name)
            record[name] = values
            self._grow_range(name, values)

    def _grow_range(self, name: str, values: np.ndarray) -> None:
        lo, hi = values.min(), values.max()
        if name in self._ranges:
            lo, hi = min(lo, self._ranges[name][0]), max(hi, self._ranges[name][1])
        self._ranges[name] = (lo, hi)


class _PlyColumns:
    """Which properties of a merged PLY go where, and its body as chunks of records."""

    def __init__(self, path: Path, header: PlyHeader):
        self.path = path
        self.header = header
        types = {name: ply_type for ply_type, name in header.properties}
        missing = [axis for axis in "xyz" if axis not in types]
        if missing:
            raise ValueError(f"{path}: the PLY has no {'/'.join(missing)} vertex property "
                             f"(properties: {[name for _, name in header.properties]})")
        self.dtype = np.dtype([(name, _PLY_NUMPY[t]) for t, name in header.properties])
        present = [c for c in _COLOURS if c in types]
        if present and (present != list(_COLOURS) or any(types[c] not in ("uchar", "uint8")
                                                          for c in _COLOURS)):
            raise ValueError(f"{path}: colours must be red, green, blue, all uchar; found "
                             f"{[(types[c], c) for c in present]}")
        self.has_colors = bool(present)
        self.has_view = "view" in types
        if self.has_view and self.dtype["view"].kind not in "iu":
            raise ValueError(f"{path}: property 'view' is {types['view']}; expected integers")
        skip = {"x", "y", "z", "view", *_COLOURS, *_NORMALS}
        self.extra_dims = tuple((name, self.dtype[name].name)
                                for _, name in header.properties if name not in skip)

    def chunks(self, chunk_points: int) -> Iterator[np.ndarray]:
        """The body as structured arrays of up to ``chunk_points`` records, read one by one
        (not memory-mapped: pages of a mapping stay in the resident set as they are read)."""
        with open(self.path, "rb") as f:
            f.seek(self.header.body_offset)
            for start in range(0, self.header.count, chunk_points):
                n = min(chunk_points, self.header.count - start)
                data = f.read(n * self.dtype.itemsize)
                if len(data) != n * self.dtype.itemsize:
                    raise ValueError(f"{self.path}: body ends inside vertex {start + n}")
                yield np.frombuffer(data, dtype=self.dtype)


def _product_points(chunk: np.ndarray, to_product, path: Path) -> np.ndarray:
    world = np.stack([chunk[axis] for axis in "xyz"], axis=1).astype(np.float64, copy=False)
    if to_product is None:
        return world
    product = np.asarray(to_product(world), dtype=np.float64)
    if product.shape != world.shape:
        raise ValueError(f"{path}: to_product returned shape {product.shape} for "
                         f"{world.shape} points")
    return product


def _bounds_pass(columns: _PlyColumns, to_product, ply_path: Path,
                 chunk_points: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(min (3,), max (3,), largest view) of the product coordinates and views of the PLY's
    points (zeros for none), read chunk by chunk; ValueError naming the file for a non-finite
    coordinate or a negative view."""
    lo, hi = np.zeros(3), np.zeros(3)
    max_view = 0
    for i, chunk in enumerate(columns.chunks(chunk_points)):
        points = _product_points(chunk, to_product, ply_path)
        if not np.isfinite(points).all():
            raise ValueError(f"{ply_path}: {int((~np.isfinite(points)).any(axis=1).sum())} "
                             "points have non-finite product coordinates")
        lo = points.min(axis=0) if i == 0 else np.minimum(lo, points.min(axis=0))
        hi = points.max(axis=0) if i == 0 else np.maximum(hi, points.max(axis=0))
        if columns.has_view:
            if chunk["view"].min() < 0:
                raise ValueError(f"{ply_path}: negative view index {chunk['view'].min()}")
            max_view = max(max_view, int(chunk["view"].max()))
    return lo, hi, max_view


def ply_to_las(ply_path: str | os.PathLike, las_path: str | os.PathLike,
               to_product: Callable[[np.ndarray], np.ndarray] | None = None,
               crs_wkt: str | None = None, chunk_points: int = 1 << 20,
               frame_json: str | None = None,
               bounds: tuple[np.ndarray, np.ndarray, int] | None = None) -> int:
    """Stream a merged PLY (``pipeline.io.ply`` layout) into a LAS/LAZ file; returns the count.

    ``to_product``: (N, 3) float64 world points -> (N, 3) float64 product coordinates (a
    ground-frame or CRS transform), called twice per chunk (a first pass finds the bounds the
    layout needs, a second writes); None = identity. ``crs_wkt``: see ``las_layout``;
    ``frame_json``: see ``LasLayout``. ``bounds``: (min (3,), max (3,), largest view) of the
    product coordinates and views, where known (the fuse markers'): the first pass is skipped
    (a quarter of the time), and the file is the same as with it.
    ``las_path`` ends in ``.laz`` (compressed) or ``.las``. Memory: about 180 bytes per point
    of ``chunk_points`` (190 MiB at the default), whatever the point count
    (``bench/las_memory.py``). ValueError naming the file for a PLY without x/y/z, with
    non-finite coordinates or with properties of the wrong type. An empty PLY gives a valid
    LAS with no points.
    """
    ply_path, las_path = Path(ply_path), Path(las_path)
    _compressed(las_path)
    if chunk_points < 1:
        raise ValueError(f"ply_to_las: chunk_points must be >= 1, got {chunk_points}")
    columns = _PlyColumns(ply_path, read_ply_header(ply_path))
    if bounds is None:
        bounds = _bounds_pass(columns, to_product, ply_path, chunk_points)
    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    max_view = int(bounds[2])
    try:
        layout = dataclasses.replace(las_layout(lo, hi, columns.extra_dims, crs_wkt=crs_wkt,
                                                max_view=max_view), frame_json=frame_json)
    except ValueError as exc:
        raise ValueError(f"{ply_path}: {exc}") from exc
    with LasWriter(las_path, layout) as writer:
        for chunk in columns.chunks(chunk_points):
            colors = (np.stack([chunk[c] for c in _COLOURS], axis=1)
                      if columns.has_colors else None)
            writer.write(_product_points(chunk, to_product, ply_path), colors=colors,
                         view=chunk["view"] if columns.has_view else None,
                         extra={name: chunk[name] for name, _ in layout.extra_dims})
    return writer.count


def read_las(path: str | os.PathLike) -> dict:
    """Read a whole LAS/LAZ file into memory (for tests and the CLI; not for big products).

    Returns: ``points`` (N, 3) float64; ``colors`` (N, 3) uint8 (RGB >> 8); ``point_source_id``
    (N,) uint16; ``view`` (N,) int64 (the ``view`` dimension where present, else
    ``point_source_id``); ``extra`` name -> (N,) of every extra-bytes dimension; ``crs_wkt``
    the file's CRS as WKT, or None; ``frame_json`` the d2hc product frame VLR, or None;
    ``system_identifier`` the header's. FileNotFoundError / ValueError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such LAS/LAZ file")
    try:
        las = laspy.read(path)
    except laspy.errors.LaspyException as exc:
        raise ValueError(f"{path}: not a readable LAS/LAZ file ({exc})") from exc
    extra = {name: np.asarray(las[name]) for name in las.point_format.extra_dimension_names}
    source_id = np.asarray(las.point_source_id)
    crs = las.header.parse_crs()
    frame = next((v.record_data.decode() for v in las.header.vlrs
                  if v.user_id == FRAME_VLR_USER and v.record_id == FRAME_VLR_RECORD), None)
    return {"points": np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)],
                               axis=1).astype(np.float64).reshape(-1, 3),
            "colors": (np.stack([np.asarray(las[c]) for c in _COLOURS], axis=1) >> 8)
            .astype(np.uint8).reshape(-1, 3),
            "point_source_id": source_id,
            "view": np.asarray(extra.get("view", source_id)).astype(np.int64),
            "extra": extra,
            "crs_wkt": None if crs is None else crs.to_wkt(),
            "frame_json": frame,
            "system_identifier": las.header.system_identifier}


def read_las_point_count(path: str | os.PathLike) -> int:
    """The point count of a LAS/LAZ file, read from its header, once the file is seen to be
    long enough to hold those points (uncompressed: point data offset + count x record
    length; LAZ: the chunk table, whose position opens the point data, starts inside it).

    Reads a few hundred bytes, not the points: for checking a product on resume.
    FileNotFoundError / ValueError naming the file when it is missing, not LAS/LAZ or cut short.
    """
    path = Path(path)
    size = path.stat().st_size
    try:
        with laspy.open(path) as f:
            header = f.header
    except laspy.errors.LaspyException as exc:
        raise ValueError(f"{path}: not a readable LAS/LAZ file ({exc})") from exc
    start = header.offset_to_point_data
    if header.are_points_compressed:
        with open(path, "rb") as f:
            f.seek(start)
            table = int.from_bytes(f.read(8).ljust(8, b"\xff"), "little", signed=True)
        complete = start + 8 <= table and table + 8 <= size    # table: version, count, ...
    else:
        complete = start + header.point_count * header.point_format.size <= size
    if not complete:
        raise ValueError(f"{path}: {size} bytes, too short for the {header.point_count} points "
                         "its header promises: truncated or damaged")
    return int(header.point_count)
