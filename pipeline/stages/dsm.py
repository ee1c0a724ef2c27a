"""The dsm stage: the digital surface model, per tile then the mosaic of the whole scene.

Keys: tile ids, then "mosaic". A tile task takes, per cell of its core, the ``dsm.percentile``
of the heights of the tile's fused points in it (NaN: no point); the mosaic pastes the
blocks, fills holes up to ``dsm.fill_max_cells`` cells and writes:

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
from pipeline.run_folder import (DSM_FILE, DSM_FILLED, DSM_PREVIEW, RASTER_DIR, block_name,
                                 raster_product_names, tile_name)
from pipeline.run_location import run_location
from pipeline.stages.rasters import (MOSAIC_KEY, block_offset, mosaic, preview, product_tags,
                                     raster_keys, raster_plan, save_array, save_block,
                                     tile_raster)
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import run_keyed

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


def mosaic_task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Paste the tiles' DSM blocks, fill holes up to ``dsm.fill_max_cells`` and write
    ``OUT/dsm.tif``, its hillshade preview and the filled array for the orthophoto."""
    from fusion.dsm import fill_holes, hillshade
    from pipeline.image_io import write_png
    from pipeline.io.geotiff import write_cog

    def work(store):
        tile_plan = raster_plan(ctx)
        heights = mosaic(ctx, tile_plan.raster, "dsm", tile_ids,
                         {"heights": (np.nan, np.float32, ())})["heights"]
        filled = fill_holes(heights, ctx.config.dsm.fill_max_cells).astype(np.float32)
        out = run_location(ctx.out)   # products written locally, uploaded to object storage
        tags = {**product_tags(ctx, "dsm"), PERCENTILE_TAG: str(ctx.config.dsm.percentile)}
        if tile_plan.gsd_m is not None:
            tags[GSD_TAG] = repr(tile_plan.gsd_m)
        out.write_with(DSM_FILE, write_cog, np.where(np.isfinite(filled), filled, DSM_NODATA)
                  .astype(np.float32), tile_plan.raster, ctx.products.crs_wkt,
                  nodata=DSM_NODATA, tags=tags)
        out.write_with(DSM_PREVIEW, write_png, preview(hillshade(filled, tile_plan.raster.cell_m)))
        save_array(ctx.out, f"{RASTER_DIR}/{DSM_FILLED}", filled)
        finite = np.isfinite(filled)
        return {"cells": int(finite.sum()), "filled_cells": int(finite.sum()
                                                                - np.isfinite(heights).sum()),
                "cell_m": tile_plan.raster.cell_m, "width": tile_plan.raster.width,
                "height": tile_plan.raster.height}

    return run_keyed("dsm", MOSAIC_KEY, ctx, work)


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
