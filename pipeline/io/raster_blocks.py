"""The per-tile raster blocks of a stage read window by window, and ``.npy`` rasters written
window by window: the two ends of a windowed mosaic, neither holding the whole raster.

Convention:
    A block file is an ``.npz`` (``pipeline.stages.rasters.save_block``) holding ``row``,
    ``col`` (its offset in the scene's raster) and arrays of shape (h, w, ...) for the tile's
    cells; an empty tile stores (0, 0, ...) arrays. Windows are ``tiling.windows.Window`` in
    the raster's cells. Cells no block covers read as the field's fill value.
"""

from __future__ import annotations

import contextlib
import os
import zipfile
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_path
from tiling.windows import Window


def _block_extent(path: Path, field: str) -> tuple[int, int, int, int]:
    """(row, col, height, width) of a block file, from its offsets and ``field``'s header."""
    with zipfile.ZipFile(path) as archive:
        with archive.open(f"{field}.npy") as f:
            version = np.lib.format.read_magic(f)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)
            shape = read(f)[0]
    with np.load(path) as block:
        return int(block["row"]), int(block["col"]), int(shape[0]), int(shape[1])


class TileBlocks:
    """The blocks of one stage's tiles, read per window through a cache of whole blocks.

    ``fields``: name -> (fill, dtype, trailing shape), e.g. ``{"rgba": (0, np.uint8, (4,))}``.
    A block is loaded whole (an ``.npz`` member cannot be read in part) and kept while the
    cache holds at most ``cache_bytes`` (least recently used blocks go first; the block being
    read always stays), so a window costs its own arrays plus at most the cache plus one block.
    """

    def __init__(self, paths: Sequence[str | os.PathLike], fields: Mapping[str, tuple],
                 cache_bytes: int) -> None:
        self.fields = dict(fields)
        self.cache_bytes = int(cache_bytes)
        first = next(iter(self.fields))
        extents = [(Path(p), _block_extent(Path(p), first)) for p in paths]
        self._blocks = [(p, e) for p, e in extents if e[2] and e[3]]
        self._extent = np.array([e for _, e in self._blocks], np.int64).reshape(-1, 4)
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cached_bytes = 0

    def _load(self, index: int) -> dict[str, np.ndarray]:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        with np.load(self._blocks[index][0]) as block:
            arrays = {name: block[name] for name in self.fields}
        self._cache[index] = arrays
        self._cached_bytes += sum(a.nbytes for a in arrays.values())
        while self._cached_bytes > self.cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= sum(a.nbytes for a in old.values())
        return arrays

    def read(self, window: Window) -> dict[str, np.ndarray]:
        """Each field's (window.height, window.width, ...) cells: the blocks pasted in."""
        out = {name: np.full((window.height, window.width, *shape), fill, dtype)
               for name, (fill, dtype, shape) in self.fields.items()}
        r0, c0 = window.row, window.col
        r1, c1 = r0 + window.height, c0 + window.width
        ext = self._extent
        hit = np.flatnonzero((ext[:, 0] < r1) & (ext[:, 0] + ext[:, 2] > r0)
                             & (ext[:, 1] < c1) & (ext[:, 1] + ext[:, 3] > c0))
        for index in hit:
            row, col, height, width = (int(v) for v in ext[index])
            arrays = self._load(int(index))
            br0, bc0 = max(r0, row), max(c0, col)
            br1, bc1 = min(r1, row + height), min(c1, col + width)
            for name in self.fields:
                out[name][br0 - r0:br1 - r0, bc0 - c0:bc1 - c0] = \
                    arrays[name][br0 - row:br1 - row, bc0 - col:bc1 - col]
        return out


class NpyWindows:
    """An (H, W) ``.npy`` file being written window by window (``write``)."""

    def __init__(self, fd: int, offset: int, shape: tuple[int, int], dtype: np.dtype) -> None:
        self._fd, self._offset, self.shape, self.dtype = fd, offset, shape, dtype

    def write(self, data: np.ndarray, window: Window) -> None:
        """Store ``data`` (window.height, window.width) at ``window`` (one write per row)."""
        data = np.ascontiguousarray(data, self.dtype)
        if data.shape != (window.height, window.width):
            raise ValueError(f"NpyWindows.write: data {data.shape} does not fit {window}")
        row_bytes, item = self.shape[1] * self.dtype.itemsize, self.dtype.itemsize
        for i in range(window.height):
            start = self._offset + (window.row + i) * row_bytes + window.col * item
            view, done = memoryview(data[i]).cast("B"), 0
            while done < len(view):
                done += os.pwrite(self._fd, view[done:], start + done)


@contextlib.contextmanager
def npy_windows(path: str | os.PathLike, shape: tuple[int, int], dtype) -> Iterator[NpyWindows]:
    """Write an (H, W) ``.npy`` at ``path`` window by window, atomically: the same bytes as
    ``np.save`` of the whole array once every cell is written; cells never written read 0."""
    dtype = np.dtype(dtype)
    with atomic_path(path) as tmp:
        header = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=tuple(shape))
        offset = header.offset
        del header
        fd = os.open(tmp, os.O_WRONLY)
        try:
            yield NpyWindows(fd, offset, tuple(shape), dtype)
        finally:
            os.close(fd)
