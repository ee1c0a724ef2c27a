"""Cloud-Optimized GeoTIFF rasters (DSM, orthophoto), written atomically (previews: PNG via
``pipeline.image_io.write_png``).

Convention:
    A raster's georeferencing is a ``tiling.raster.RasterGrid``: north-up square cells on the
    lattice of multiples of ``cell_m`` in product coordinates; the GeoTIFF geotransform is
    ``grid.transform()`` (pixel corners, ``AREA_OR_POINT=Area``). Product coordinates are
    either a CRS (the file carries it, e.g. EPSG:32632) or a local frame (the file carries no
    CRS at all); the dataset tag ``D2HC_FRAME`` says which (``crs`` / ``local``), and any other
    tags of the caller (e.g. the ground frame as JSON) sit beside it in the default domain.

No data: in memory, float rasters mark missing cells with NaN. On disk they store
``nodata`` (default -9999.0, what most GIS tools expect) in those cells with the GeoTIFF
nodata tag set, and ``read_raster`` turns it back into NaN. Integer rasters (the uint8 RGBA
orthophoto) carry no nodata value: their validity is the alpha band.

Writer: windows of the raster go to a tiled GeoTIFF staged beside the file (``cog_writer``);
GDAL's own COG driver (GDAL >= 3.1) then copies it into the COG and builds the overviews from
it through a bounded block cache, so no process holds the whole raster (``write_cog`` is the
one-window case, for callers that have the array). 512 x 512 tiles, DEFLATE with the
predictor suited to the data type, internal overviews (halving until the raster fits one
tile, resampled with ``overview_resampling``, honouring nodata and alpha). rio-cogeo is used
only to validate.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import rasterio
import rasterio.shutil
import rasterio.windows
from rasterio.crs import CRS
from rasterio.enums import ColorInterp
from rasterio.errors import CRSError
from rio_cogeo.cogeo import cog_validate

from pipeline.io.atomic import atomic_path, temporary_name
from tiling.raster import RasterGrid
from tiling.windows import Window

FRAME_TAG = "D2HC_FRAME"
"""Dataset tag naming the kind of product coordinates: ``crs`` or ``local``."""
# The tags d2hc's rasters carry beside it (written by the dsm and ortho stages, read by
# ``pipeline.product_eval``):
PRODUCT_TAG = "D2HC_PRODUCT"
"""What the raster is: ``dsm`` or ``ortho``."""
PRODUCT_FRAME_TAG = "D2HC_PRODUCT_FRAME"
"""The ``tiling.ProductFrame`` as JSON: maps the scene's coordinates onto the raster's."""
PERCENTILE_TAG = "D2HC_PERCENTILE"
"""The DSM's cell statistic: the percentile of the heights of a cell's points."""
GSD_TAG = "D2HC_GSD_M"
"""The views' median ground sample distance (metres) the DSM's cell was made from."""
BLOCK_SIZE = 512
"""Side of the COG's internal tiles, pixels."""
DEFAULT_FLOAT_NODATA = -9999.0
"""Value stored on disk in the missing cells of float rasters."""
DEFAULT_CACHE_MB = 64
"""GDAL's block cache while a COG is written (MB): what copying and overviews may hold."""

OverviewResampling = Literal["nearest", "average", "bilinear", "cubic", "cubicspline",
                             "lanczos", "mode", "rms"]
_RESAMPLINGS = OverviewResampling.__args__
_TAG_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")
_GDAL_TAGS = ("AREA_OR_POINT",)
_DTYPES = ("uint8", "uint16", "int16", "uint32", "int32", "float32", "float64")


def _bands(data, grid: RasterGrid, path: Path) -> np.ndarray:
    array = np.asarray(data)
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[1:] != grid.shape or array.shape[0] < 1:
        raise ValueError(f"{path}: data must be (H, W) or (bands, H, W) with (H, W) = "
                         f"{grid.shape} of the grid, got shape {np.shape(data)}")
    if array.dtype.name not in _DTYPES:
        raise ValueError(f"{path}: unsupported data type {array.dtype}; use one of {_DTYPES}")
    return array


def _colour_interpretation(dtype: np.dtype, count: int) -> list[ColorInterp] | None:
    """RGB(A) for 3- or 4-band uint8 rasters (photometric RGB, 4th band alpha), else None."""
    if dtype != np.uint8 or count not in (3, 4):
        return None
    rgba = [ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha]
    return rgba[:count]


def _check_tags(tags: Mapping[str, str] | None, path: Path) -> dict[str, str]:
    tags = dict(tags or {})
    for key, value in tags.items():
        if not isinstance(key, str) or not _TAG_KEY.match(key):
            raise ValueError(f"{path}: tag name {key!r} must match {_TAG_KEY.pattern}")
        if key == FRAME_TAG or key in _GDAL_TAGS:
            raise ValueError(f"{path}: tag {key!r} is set by the writer, not the caller")
        if not isinstance(value, str):
            raise ValueError(f"{path}: tag {key!r} must be a string (e.g. JSON), got "
                             f"{type(value).__name__}")
    return tags


def write_cog(path: str | os.PathLike, data, grid: RasterGrid, crs_wkt: str | None,
              nodata: float | None = None, tags: Mapping[str, str] | None = None,
              band_names: Sequence[str] | None = None,
              overview_resampling: OverviewResampling = "average") -> None:
    """Write ``data`` (H, W) or (bands, H, W) on ``grid`` as a Cloud-Optimized GeoTIFF, atomically.

    The whole array at once: ``cog_writer`` with one window (see there for the arguments).
    Float data: NaN cells are stored as ``nodata`` (default -9999.0; NaN allowed); cells
    already holding ``nodata`` are missing too, so the caller may pass either form.
    """
    path = Path(path)
    array = _bands(data, grid, path)
    with cog_writer(path, grid, array.shape[0], array.dtype, crs_wkt, nodata, tags, band_names,
                    overview_resampling) as writer:
        writer.write(array, Window(0, 0, grid.height, grid.width))


@contextlib.contextmanager
def _scratch(path: Path) -> Iterator[Path]:
    """A hidden, unique sibling path of ``path``, removed afterwards with whatever GDAL put
    beside it (``.aux.xml``, ``.ovr``)."""
    scratch = temporary_name(path, keep_suffix=True)
    try:
        yield scratch
    finally:
        with os.scandir(scratch.parent) as entries:  # a fresh uuid in the name: only ours
            ours = [Path(e.path) for e in entries if e.name.startswith(scratch.name)]
        for leftover in ours:
            leftover.unlink(missing_ok=True)


class CogWindows:
    """A COG being written window by window (``write``); see ``cog_writer``."""

    def __init__(self, dataset, count: int, dtype: np.dtype, nodata: float | None,
                 path: Path) -> None:
        self._dataset, self.count, self.dtype, self._nodata = dataset, count, dtype, nodata
        self._path = path

    def write(self, data, window: Window) -> None:
        """Store ``data`` (h, w) or (bands, h, w) at ``window`` of the grid; float NaN cells
        become the nodata value."""
        array = np.asarray(data)
        if array.ndim == 2:
            array = array[None]
        if array.shape != (self.count, window.height, window.width) or array.dtype != self.dtype:
            raise ValueError(f"{self._path}: window data must be {self.dtype} "
                             f"({self.count}, {window.height}, {window.width}), got "
                             f"{array.dtype} {np.shape(data)}")
        if self._nodata is not None and not np.isnan(self._nodata):
            array = np.where(np.isnan(array), np.asarray(self._nodata, array.dtype), array)
        self._dataset.write(array, window=rasterio.windows.Window(window.col, window.row,
                                                                  window.width, window.height))


@contextlib.contextmanager
def cog_writer(path: str | os.PathLike, grid: RasterGrid, count: int, dtype,
               crs_wkt: str | None, nodata: float | None = None,
               tags: Mapping[str, str] | None = None, band_names: Sequence[str] | None = None,
               overview_resampling: OverviewResampling = "average",
               cache_mb: int = DEFAULT_CACHE_MB) -> Iterator[CogWindows]:
    """Write a ``count``-band Cloud-Optimized GeoTIFF on ``grid`` window by window, atomically:
    ``with cog_writer(...) as cog: cog.write(block, window)`` for windows that cover the grid.

    ``crs_wkt``: the CRS of the product coordinates (WKT, or anything
    ``rasterio.crs.CRS.from_user_input`` takes, e.g. ``"EPSG:32632"``), or None for a local
    frame: then the file has no CRS and ``D2HC_FRAME=local``. Float rasters get ``nodata``
    (default -9999.0); integer rasters take none (use an alpha band). 3- and 4-band uint8 data
    is written as RGB (photometric RGB), the 4th band as alpha. ``tags``: string values for
    the dataset's default metadata domain; ``band_names``: one description per band.

    The windows go to a tiled GeoTIFF staged beside ``path`` (``BLOCK_SIZE`` tiles, ZSTD
    level 1); on leaving the block GDAL's COG driver copies it into the COG and builds the
    overviews from it, both through GDAL's block cache held to ``cache_mb`` MB, so memory
    does not grow with the raster (disk: the staged file and a third of the COG for the
    overviews, removed after). The file appears under ``path`` only once complete; on error
    nothing is left behind.
    """
    path = Path(path)
    if not isinstance(grid, RasterGrid):
        raise TypeError(f"{path}: grid must be a RasterGrid, got {type(grid).__name__}")
    dtype = np.dtype(dtype)
    if dtype.name not in _DTYPES or int(count) < 1:
        raise ValueError(f"{path}: need at least one band of a data type in {_DTYPES}, got "
                         f"{count} of {dtype}")
    count = int(count)
    tags = _check_tags(tags, path)
    if overview_resampling not in _RESAMPLINGS:
        raise ValueError(f"{path}: overview_resampling must be one of {_RESAMPLINGS}, "
                         f"got {overview_resampling!r}")
    if band_names is not None:
        band_names = list(band_names)
        if len(band_names) != count or not all(isinstance(n, str) for n in band_names):
            raise ValueError(f"{path}: band_names must be {count} strings, got {band_names!r}")
    if np.issubdtype(dtype, np.floating):
        nodata = DEFAULT_FLOAT_NODATA if nodata is None else float(nodata)
    elif nodata is not None:
        raise ValueError(f"{path}: integer rasters take no nodata value (got {nodata!r}); "
                         f"mark invalid pixels with an alpha band")
    try:
        crs = None if crs_wkt is None else CRS.from_user_input(crs_wkt)
    except (CRSError, ValueError, TypeError) as exc:  # e.g. 'EPSG:x' fails in int()
        raise ValueError(f"{path}: cannot interpret the CRS {crs_wkt!r}: {exc}") from None
    tags[FRAME_TAG] = "local" if crs is None else "crs"
    staged = dict(driver="GTiff", width=grid.width, height=grid.height, count=count,
                  dtype=dtype.name, transform=grid.transform(), crs=crs, nodata=nodata,
                  tiled=True, blockxsize=BLOCK_SIZE, blockysize=BLOCK_SIZE, compress="ZSTD",
                  zstd_level=1, bigtiff="IF_SAFER")
    cog = dict(driver="COG", blocksize=BLOCK_SIZE, compress="DEFLATE", predictor="YES",
               overview_resampling=overview_resampling.upper(), bigtiff="IF_SAFER")
    colours = _colour_interpretation(dtype, count)
    with (rasterio.Env(GDAL_CACHEMAX=int(cache_mb) * 2 ** 20),
          atomic_path(path, side_files=True) as tmp,  # GDAL may add an .aux.xml beside it
          _scratch(tmp) as source):
        with rasterio.open(source, "w", **staged) as dst:
            if colours is not None:
                dst.colorinterp = colours
            if band_names is not None:
                dst.descriptions = tuple(band_names)
            dst.update_tags(**tags)
            yield CogWindows(dst, count, dtype, nodata, path)
        rasterio.shutil.copy(source, tmp, **cog)


def grid_from_transform(transform, width: int, height: int, name: str = "raster") -> RasterGrid:
    """The ``RasterGrid`` of a geotransform, or ValueError naming ``name``.

    The transform must be north-up (no rotation), with square cells (``a == -e`` up to 1e-12
    relative) and an origin on the lattice of its cell size: within 1e-6 of a cell of an
    integer multiple of ``a`` (which absorbs files whose origin was written as a rounded
    decimal). The grid then holds the exact lattice indices.
    """
    a, b, c, d, e, f = (float(v) for v in tuple(transform)[:6])
    if b != 0.0 or d != 0.0 or not a > 0 or not np.isclose(-e, a, rtol=1e-12, atol=0.0):
        raise ValueError(f"{name}: the geotransform {tuple(transform)[:6]} is not north-up with "
                         f"square cells")
    col0, row0 = round(c / a), round(f / a)
    if abs(c - col0 * a) > 1e-6 * a or abs(f - row0 * a) > 1e-6 * a:
        raise ValueError(f"{name}: the raster origin ({c!r}, {f!r}) is not on the lattice of "
                         f"multiples of its cell size {a!r}")
    return RasterGrid(a, int(col0), int(row0), int(width), int(height))


def read_raster(path: str | os.PathLike) -> tuple[np.ndarray, RasterGrid, str | None, dict]:
    """Read a GeoTIFF: ``(data, grid, crs_wkt or None, tags)``.

    ``data`` is (H, W) for a one-band raster, else (bands, H, W), in the stored data type;
    for float rasters the nodata value becomes NaN. ``tags`` is the default metadata domain
    (``D2HC_FRAME`` included when written here) without GDAL's own ``AREA_OR_POINT``.
    ValueError naming the file when its transform is not a lattice ``RasterGrid``.
    """
    path = Path(path)
    with rasterio.open(path) as src:
        grid = grid_from_transform(src.transform, src.width, src.height, str(path))
        data = src.read()
        nodata = src.nodata
        crs_wkt = src.crs.to_wkt() if src.crs is not None else None
        tags = {k: v for k, v in src.tags().items() if k not in _GDAL_TAGS}
    if np.issubdtype(data.dtype, np.floating) and nodata is not None and not np.isnan(nodata):
        data[data == nodata] = np.nan
    return (data[0] if data.shape[0] == 1 else data), grid, crs_wkt, tags


def is_valid_cog(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a valid Cloud-Optimized GeoTIFF (rio-cogeo's validator, warnings
    allowed); FileNotFoundError when it does not exist."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    return bool(cog_validate(path, quiet=True)[0])
