"""What the raster stages (dsm, ortho) share: their tile's part of the scene's raster, the
blocks each tile writes and the mosaic that pastes them.

Per tile, a task computes the cells of the scene's raster (``TilePlan.raster``) that lie in the
tile's core: the tile edges lie on cell edges, so the tiles partition the cells and the mosaic
is the tiles' blocks pasted side by side, with no seam and no cell twice. Blocks go to
``OUT/rasters/<stage>/<tile id>.npz`` (arrays and their ``row``, ``col`` in the raster).
"""

from __future__ import annotations

import io

import numpy as np

from pipeline.io.geotiff import PRODUCT_FRAME_TAG, PRODUCT_TAG
from pipeline.run_folder import TilePlan, block_name, read_tile_plan
from pipeline.run_location import run_location
from pipeline.stages.records import RunContext
from tiling.raster import RasterGrid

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


def mosaic(ctx: RunContext, raster: RasterGrid, stage: str, tile_ids, fields: dict
           ) -> dict[str, np.ndarray]:
    """The blocks of ``tile_ids`` pasted into whole-raster arrays; ``fields`` name -> (fill,
    dtype, extra trailing shape)."""
    out = {name: np.full((raster.height, raster.width, *shape), fill, dtype)
           for name, (fill, dtype, shape) in fields.items()}
    for tile_id in tile_ids:
        saved = io.BytesIO(run_location(ctx.out).read_bytes(block_name(stage, tile_id)))
        with np.load(saved) as block:
            row, col = int(block["row"]), int(block["col"])
            for name in fields:
                data = block[name]
                if data.size:
                    out[name][row:row + data.shape[0], col:col + data.shape[1]] = data
    return out


def preview(image: np.ndarray) -> np.ndarray:
    """``image`` shrunk (area average) so its longer side is at most PREVIEW_MAX_PX."""
    import cv2

    height, width = image.shape[:2]
    scale = PREVIEW_MAX_PX / max(height, width, 1)
    if scale >= 1:
        return image
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)
