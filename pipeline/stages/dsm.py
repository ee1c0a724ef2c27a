"""The dsm stage: the digital surface model, per tile then the mosaic of the whole scene.

Keys: tile ids, then "mosaic". A tile task takes, per cell of its core, the ``dsm.percentile``
of the heights of the tile's fused points in it (NaN: no point); the mosaic pastes the
blocks, fills holes up to ``dsm.fill_max_cells`` cells and writes, window by window within
``cluster.mosaic_memory_mb`` (``write_dsm_mosaic``):

    OUT/dsm.tif                 float32 COG, nodata -9999 (pipeline.io.geotiff)
    OUT/dsm_hillshade.png       preview
    OUT/rasters/dsm_filled.npy  the filled DSM (NaN = nodata), read by the ortho tiles

It runs once the merged cloud is there, on the tile plan's raster (none with ``dsm.enabled``
false). Fingerprint ``config/dsm``. On a resume a mosaic whose files are missing is redone.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pipeline.io.geotiff import GSD_TAG, PERCENTILE_TAG
from pipeline.io.raster_blocks import TileBlocks, npy_windows
from pipeline.run_folder import (DSM_FILE, DSM_FILLED, DSM_PREVIEW, RASTER_DIR, block_name,
                                 raster_product_names, tile_name)
from pipeline.run_location import run_location
from pipeline.stages.rasters import (MOSAIC_KEY, MosaicBudget, Preview, block_offset,
                                     mosaic_budget, product_tags, raster_keys, raster_plan,
                                     save_block, tile_blocks, tile_raster)
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import run_keyed
from tiling.raster import RasterGrid

log = logging.getLogger("pipeline.stages")

DSM_NODATA = -9999.0


def plan(run: PlanContext) -> list[Task]:
    """Tasks for the tiles without a DSM block and the mosaic after them (the mosaic is
    redone whenever a tile is); none before the merge or without a raster."""
    store, tile_plan = run.store, run.tile_plan
    if not store.is_done("merge", "run") or tile_plan is None or tile_plan.raster is None:
        return []
    done = set(store.done_keys("dsm"))
    pending = [t for t in tile_plan.tiles if t.id not in done]
    if not pending and MOSAIC_KEY in done:
        return []
    store.forget("dsm", MOSAIC_KEY)
    tiles = [Task(task_key("dsm", t.id, run.token), "dsm", (t.id,), task, (run.ctx, t.id))
             for t in pending]
    return tiles + [Task(task_key("dsm", MOSAIC_KEY, run.token), "dsm", (MOSAIC_KEY,),
                         mosaic_task, (run.ctx, tuple(t.id for t in tile_plan.tiles)),
                         tuple(t.key for t in tiles))]


def task(ctx: RunContext, tile_id: str, *after) -> TaskReport:
    """The DSM cells of tile ``tile_id``: per cell of its core, the ``dsm.percentile`` of the
    heights of the tile's fused points in it (NaN: no point)."""
    from fusion.dsm import cell_heights
    from pipeline.io.ply import read_ply

    def work(store):
        tile_plan = raster_plan(ctx)
        sub = tile_raster(ctx, tile_plan, tile_id)
        if sub is None:
            heights, counts = np.zeros((0, 0), np.float32), np.zeros((0, 0), np.int32)
        else:
            with run_location(ctx.out).reading(tile_name(tile_id)) as ply:
                points = read_ply(ply).points
            xyz = ctx.products.from_file(points)
            heights, counts = cell_heights(xyz[:, :2], xyz[:, 2], sub, ctx.config.dsm.percentile)
        row, col = block_offset(tile_plan.raster, sub)
        save_block(ctx.out, block_name("dsm", tile_id), heights=heights, counts=counts,
                   row=row, col=col)
        return {"cells": int(np.isfinite(heights).sum())}

    return run_keyed("dsm", tile_id, ctx, work)


DSM_BYTES_PER_CELL = 64
"""Peak bytes per cell of a window (grown by its halo) in the DSM mosaic: the heights, their
filled copy and hillshade's float64 temporaries (measured with tracemalloc, rounded up)."""


def mosaic_task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Paste the tiles' DSM blocks, fill holes up to ``dsm.fill_max_cells`` and write
    ``OUT/dsm.tif``, its hillshade preview and the filled array for the orthophoto, window
    by window (``write_dsm_mosaic``)."""

    def work(store):
        tile_plan = raster_plan(ctx)
        tags = {**product_tags(ctx, "dsm"), PERCENTILE_TAG: str(ctx.config.dsm.percentile)}
        if tile_plan.gsd_m is not None:
            tags[GSD_TAG] = repr(tile_plan.gsd_m)
        budget = mosaic_budget(ctx)
        out = run_location(ctx.out)   # products written locally, uploaded to object storage
        with (tile_blocks(ctx, "dsm", tile_ids, {"heights": (np.nan, np.float32, ())},
                          budget) as blocks,
              out.writing(DSM_FILE) as dsm_path, out.writing(DSM_PREVIEW) as preview_path,
              out.writing(f"{RASTER_DIR}/{DSM_FILLED}") as filled_path):
            counts = write_dsm_mosaic((dsm_path, preview_path, filled_path), blocks,
                                      tile_plan.raster, ctx.config.dsm.fill_max_cells,
                                      ctx.products.crs_wkt, tags, budget)
        return {**counts, "cell_m": tile_plan.raster.cell_m, "width": tile_plan.raster.width,
                "height": tile_plan.raster.height}

    return run_keyed("dsm", MOSAIC_KEY, ctx, work)


def write_dsm_mosaic(paths: tuple[Path, Path, Path], blocks: TileBlocks, raster: RasterGrid,
                     fill_max_cells: int, crs_wkt: str | None, tags: dict,
                     budget: MosaicBudget) -> dict:
    """The DSM COG, its hillshade preview and the filled ``.npy`` (``paths``: OUT/dsm.tif,
    OUT/dsm_hillshade.png, OUT/rasters/dsm_filled.npy or local copies of them) from the tile
    blocks, window by window; returns the counts of finite and of filled cells.

    Each window is read with a halo of ``fill_max_cells + 1`` cells: a hole that reaches a
    window's cells or their one-cell hillshade halo and is small enough to be filled lies
    wholly inside it with its border (an 8-connected hole leaving the halo spans more than
    ``fill_max_cells`` cells), and ``fill_holes`` solves each hole on its own, so the filled
    cells and the hillshade (central differences over the one-cell halo, one-sided only at the
    raster's edges) equal those of the whole raster bit for bit.
    """
    from fusion.dsm import fill_holes, hillshade
    from pipeline.image_io import write_png
    from pipeline.io.geotiff import cog_writer

    halo = fill_max_cells + 1
    shade = Preview(raster.shape)
    windows = budget.windows(raster.shape, DSM_BYTES_PER_CELL, halo, shade.nbytes)
    dsm_path, preview_path, filled_path = paths
    cells = filled_cells = 0
    with (cog_writer(dsm_path, raster, 1, np.float32, crs_wkt, nodata=DSM_NODATA,
                     tags=tags, cache_mb=budget.gdal_cache_mb) as cog,
          npy_windows(filled_path, raster.shape, np.float32) as npy):
        for window in windows:
            outer = window.grown(halo, raster.shape)
            heights = blocks.read(outer)["heights"]
            filled = fill_holes(heights, fill_max_cells).astype(np.float32)
            lit = window.grown(1, raster.shape)
            shade.add(hillshade(filled[lit.within(outer)], raster.cell_m)[window.within(lit)],
                      window)
            core = window.within(outer)
            cog.write(filled[core], window)
            npy.write(filled[core], window)
            finite = int(np.isfinite(filled[core]).sum())
            cells += finite
            filled_cells += finite - int(np.isfinite(heights[core]).sum())
    write_png(preview_path, shade.image())
    return {"cells": cells, "filled_cells": filled_cells}


def verify(run: PlanContext) -> list[Task]:
    """Forget the mosaic when one of its files is missing."""
    products, out = raster_product_names("dsm"), run_location(run.ctx.out)
    if run.store.is_done("dsm", MOSAIC_KEY) and not all(out.exists(p) for p in products):
        log.warning("the dsm products %s are missing; they are made again", ", ".join(products))
        run.store.forget("dsm", MOSAIC_KEY)
    return []


def _outputs(out: Path, config: dict) -> list[Output]:
    if not (config.get("dsm") or {}).get("enabled", True):
        return []
    return [Output(out / DSM_FILE, "digital surface model (GeoTIFF)", "product"),
            Output(out / DSM_PREVIEW, "DSM hillshade preview (PNG)", "aux"),
            Output(out / RASTER_DIR / DSM_FILLED, "the filled DSM (NumPy)")]


def _count_keys(num_views: int, tile_plan, config: dict) -> int | None:
    """One per tile plus the mosaic."""
    return raster_keys(num_views, tile_plan, 1)


STAGE = Stage(name="dsm", keyed_by="tile", upstream=("tile", "fuse", "merge"), plan=plan,
              task=task, verify=verify, config_sections=("dsm",), outputs=_outputs,
              count_keys=_count_keys)
