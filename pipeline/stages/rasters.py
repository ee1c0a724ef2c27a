"""What the raster stages (dsm, ortho) share: their tile's part of the scene's raster, the
blocks each tile writes and the mosaic that pastes them.

Per tile, a task computes the cells of the scene's raster (``TilePlan.raster``) that lie in the
tile's core: the tile edges lie on cell edges, so the tiles partition the cells and the mosaic
is the tiles' blocks pasted side by side, with no seam and no cell twice. Blocks go to
``OUT/rasters/<stage>/<tile id>.npz`` (arrays and their ``row``, ``col`` in the raster).

The mosaic never holds the whole raster: it walks windows of it (``tiling.windows``, sides
multiples of the COG's 512-cell blocks) sized so that one window's arrays, the cache of
decoded tile blocks and GDAL's cache stay within ``cluster.mosaic_memory_mb``
(``MosaicBudget``), reads each window from the blocks it overlaps (``TileBlocks``), and writes
the COG, the ``.npy`` rasters and a decimated preview (``Preview``) window by window.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from pipeline.io.geotiff import BLOCK_SIZE, PRODUCT_FRAME_TAG, PRODUCT_TAG
from pipeline.io.raster_blocks import TileBlocks
from pipeline.run_folder import TilePlan, block_name, read_tile_plan
from pipeline.run_location import run_location
from pipeline.stages.records import RunContext
from tiling.raster import RasterGrid
from tiling.windows import Window, raster_windows, window_side

PREVIEW_MAX_PX = 2048
MOSAIC_KEY = "mosaic"
"""Key of the dsm and ortho stages' whole-scene raster (their other keys are tile ids)."""


def raster_plan(ctx: RunContext) -> TilePlan:
    """The run's tile plan; RuntimeError when it has no raster (made with the DSM off)."""
    plan = read_tile_plan(ctx.out)
    if plan is None or plan.raster is None:
        raise RuntimeError(f"{ctx.out}: the tile plan has no raster (rerun with --restart-from "
                           "tile)")
    return plan


def tile_raster(ctx: RunContext, plan: TilePlan, tile_id: str) -> RasterGrid | None:
    """The part of ``plan``'s raster in tile ``tile_id``'s core (None: no cell)."""
    core = plan.grid.core_bounds()[plan.grid.index_of_id(tile_id)]
    return plan.raster.sub_grid(ctx.products.uv_to_xy(core))


def raster_keys(num_views: int, plan: TilePlan | None, extra: int) -> int | None:
    """Keys of a raster stage when complete: one per tile plus ``extra`` whole-scene keys, 0
    when the plan has no raster or no tile; None before the tile stage."""
    if plan is None:
        return None
    tiles = len(plan.tiles) if plan.raster is not None else 0
    return tiles and tiles + extra


def save_block(out: str, name: str, **arrays) -> None:
    """Write ``name`` (relative to the run folder ``out``) as ``.npz`` of ``arrays``, whole."""
    run_location(out).write_arrays(name, **arrays)


def save_array(out: str, name: str, array: np.ndarray) -> None:
    run_location(out).write_arrays(name, array)


def load_array(out: str, name: str) -> np.ndarray:
    """The ``.npy`` array ``name`` of the run folder ``out``: memory-mapped when local, read
    whole from object storage."""
    location = run_location(out)
    if location.is_local:
        return np.load(location.local_path(name), mmap_mode="r")
    return np.load(io.BytesIO(location.read_bytes(name)))


def block_offset(raster: RasterGrid, sub: RasterGrid | None) -> tuple[int, int]:
    return (0, 0) if sub is None else raster.window(sub)


def product_tags(ctx: RunContext, what: str) -> dict:
    """GeoTIFF tags: what the raster is and the product frame (eval maps clouds with it)."""
    return {PRODUCT_TAG: what, PRODUCT_FRAME_TAG: ctx.products.frame_json()}


@dataclass(frozen=True)
class MosaicBudget:
    """How a mosaic task shares ``cluster.mosaic_memory_mb`` out: GDAL's block cache while
    the COG is copied (an eighth, at most 256 MB), the cache of decoded tile blocks (a
    quarter) and the arrays of one window and the preview (the rest)."""

    memory_mb: int

    @property
    def gdal_cache_mb(self) -> int:
        return max(8, min(256, self.memory_mb // 8))

    @property
    def block_cache_bytes(self) -> int:
        return self.memory_mb * 2 ** 20 // 4

    def windows(self, shape: tuple[int, int], bytes_per_cell: float, halo: int,
                preview_bytes: int) -> list[Window]:
        """Windows of a raster of ``shape`` whose cells, grown by ``halo``, take at most the
        window's share at ``bytes_per_cell`` (at least one ``BLOCK_SIZE`` square)."""
        share = self.memory_mb * 2 ** 20 * 5 // 8 - preview_bytes
        side = window_side(max(share, 1), bytes_per_cell, halo, BLOCK_SIZE)
        return raster_windows(shape, side)


def mosaic_budget(ctx: RunContext) -> MosaicBudget:
    return MosaicBudget(ctx.config.cluster.mosaic_memory_mb)


@contextlib.contextmanager
def tile_blocks(ctx: RunContext, stage: str, tile_ids, fields: dict,
                budget: MosaicBudget) -> Iterator[TileBlocks]:
    """The blocks of ``tile_ids`` of ``stage``, read per window; ``fields`` name -> (fill,
    dtype, extra trailing shape)."""
    location = run_location(ctx.out)
    names = [block_name(stage, t) for t in tile_ids]
    with contextlib.ExitStack() as stack:
        # local blocks are read in place; blocks on object storage through downloaded copies
        paths = [location.local_path(n) if location.is_local
                 else stack.enter_context(location.reading(n)) for n in names]
        yield TileBlocks(paths, fields, budget.block_cache_bytes)


class Preview:
    """A preview of an (H, W[, C]) uint8 raster built window by window (``add``), by
    decimation: with ``factor = ceil(max(H, W) / PREVIEW_MAX_PX)``, preview pixel (i, j) is
    the mean, rounded half up, of the raster's cells in rows ``[i f, (i + 1) f)`` and columns
    ``[j f, (j + 1) f)`` (fewer at the east and south edges). A raster that fits is its own
    preview (factor 1)."""

    def __init__(self, shape: tuple[int, int], channels: tuple[int, ...] = ()) -> None:
        height, width = shape
        self.shape = (height, width)
        self.factor = max(1, -(-max(height, width) // PREVIEW_MAX_PX))
        f = self.factor
        self._sums = np.zeros((-(-height // f), -(-width // f), *channels),
                              np.uint8 if f == 1 else np.uint32)

    @property
    def nbytes(self) -> int:
        return self._sums.nbytes

    def add(self, image: np.ndarray, window: Window) -> None:
        """The raster's cells ``image`` (window.height, window.width[, C]) at ``window``."""
        f = self.factor
        if f == 1:
            self._sums[window.slices()] = image
            return
        part = image
        for axis, start, size in ((0, window.row, window.height), (1, window.col, window.width)):
            cuts = np.flatnonzero((start + np.arange(size)) % f == 0)
            cuts = cuts if len(cuts) and cuts[0] == 0 else np.r_[0, cuts]
            part = np.add.reduceat(part, cuts, axis=axis, dtype=np.uint32)
        r, c = window.row // f, window.col // f
        self._sums[r:r + part.shape[0], c:c + part.shape[1]] += part

    def image(self) -> np.ndarray:
        """The preview, uint8 (ceil(H / f), ceil(W / f)[, C])."""
        f = self.factor
        if f == 1:
            return self._sums
        rows = np.diff(np.minimum(np.arange(self._sums.shape[0] + 1) * f, self.shape[0]))
        cols = np.diff(np.minimum(np.arange(self._sums.shape[1] + 1) * f, self.shape[1]))
        out = np.empty(self._sums.shape, np.uint8)
        for r in range(0, len(rows), 256):        # 256 preview rows at a time: small temporaries
            counts = (rows[r:r + 256, None] * cols[None, :]).astype(np.uint32)
            counts = counts.reshape(counts.shape + (1,) * (self._sums.ndim - 2))
            out[r:r + 256] = (self._sums[r:r + 256] + counts // 2) // counts
        return out
