"""Stage functions of the raster products and the report: dsm, ortho (per tile, then the
mosaic of the whole scene) and report.

Per tile, a task computes the cells of the scene's raster (``TilePlan.raster``) that lie in the
tile's core: the tile edges lie on cell edges, so the tiles partition the cells and the mosaic
is the tiles' blocks pasted side by side, with no seam and no cell twice. Blocks go to
``OUT/rasters/<stage>/<tile id>.npz``; the mosaic key ("mosaic") pastes them, finishes the
whole raster (the DSM's hole filling needs the neighbours' cells) and writes the products:

    OUT/dsm.tif               float32 COG, nodata -9999 (pipeline.io.geotiff)
    OUT/dsm_hillshade.png     preview
    OUT/rasters/dsm_filled.npy  the filled DSM (NaN = nodata), read by the ortho tiles
    OUT/ortho.tif             RGBA uint8 COG on the DSM's grid
    OUT/ortho.png             preview
    OUT/rasters/coverage.npy  (H, W) uint16 views that see each cell

Like every stage, a task skips keys marked done and writes whole files atomically before its
marker.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np

from pipeline.disk import is_disk_error
from pipeline.io.atomic import write_arrays_atomic
from pipeline.run_folder import (COVERAGE, DSM_FILE, DSM_FILLED, DSM_PREVIEW, ORTHO_FILE,
                                 ORTHO_GAINS, ORTHO_PREVIEW, RASTER_DIR, TilePlan, block_path,
                                 read_tile_plan, tile_path)
from pipeline.runner.stages import task_report, worker_scene
from pipeline.runner.tasks import RunContext, TaskReport
from pipeline.store import RunStore
from tiling import assign_views_to_tiles
from tiling.raster import RasterGrid

log = logging.getLogger(__name__)

DSM_NODATA = -9999.0
PREVIEW_MAX_PX = 2048
MOSAIC_KEY = "mosaic"
"""Key of the dsm and ortho stages' whole-scene raster (their other keys are tile ids)."""
GAINS_KEY = "gains"
"""Key of the ortho stage's exposure gains of the whole scene (before its tiles)."""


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


def _save_block(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_arrays_atomic(path, **arrays)


def _save_array(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_arrays_atomic(path, array)


def _block_offset(raster: RasterGrid, sub: RasterGrid | None) -> tuple[int, int]:
    return (0, 0) if sub is None else raster.window(sub)


def _tags(ctx: RunContext, what: str) -> dict:
    """GeoTIFF tags: what the raster is and the product frame (eval maps clouds with it)."""
    return {"D2HC_PRODUCT": what, "D2HC_PRODUCT_FRAME": ctx.products.frame_json()}


def _run_keyed(stage: str, key: str, ctx: RunContext, work) -> TaskReport:
    """Skip ``key`` when done, else run ``work(store) -> info`` (a dict for the done marker)
    and mark it done; per-key errors are recorded (disk errors stop the run)."""
    started, clock = time.time(), time.perf_counter()
    store = RunStore(ctx.out)
    if store.is_done(stage, key):
        return task_report(stage, f"{stage}-{key}", started, clock, skipped=(key,))
    try:
        info = work(store)
        store.mark_done(stage, key, info)
    except Exception as exc:
        if is_disk_error(exc):
            raise
        log.warning("%s of %s failed: %s", stage, key, exc)
        store.mark_failed(stage, key, exc)
        return task_report(stage, f"{stage}-{key}", started, clock, failed=(key,))
    return task_report(stage, f"{stage}-{key}", started, clock, computed=(key,))


# --- dsm --------------------------------------------------------------------------------------
def dsm_task(ctx: RunContext, tile_id: str, *after) -> TaskReport:
    """The DSM cells of tile ``tile_id``: per cell of its core, the ``dsm.percentile`` of the
    heights of the tile's fused points in it (NaN: no point)."""
    from fusion.dsm import cell_heights
    from pipeline.io.ply import read_ply

    def work(store):
        plan = raster_plan(ctx)
        sub = tile_raster(ctx, plan, tile_id)
        if sub is None:
            heights, counts = np.zeros((0, 0), np.float32), np.zeros((0, 0), np.int32)
        else:
            points = read_ply(tile_path(ctx.out, tile_id)).points
            xyz = ctx.products.from_file(points)
            heights, counts = cell_heights(xyz[:, :2], xyz[:, 2], sub, ctx.config.dsm.percentile)
        row, col = _block_offset(plan.raster, sub)
        _save_block(block_path(ctx.out, "dsm", tile_id), heights=heights, counts=counts,
                    row=row, col=col)
        return {"cells": int(np.isfinite(heights).sum())}

    return _run_keyed("dsm", tile_id, ctx, work)


def _mosaic(ctx: RunContext, raster: RasterGrid, stage: str, tile_ids, fields: dict
            ) -> dict[str, np.ndarray]:
    """The blocks of ``tile_ids`` pasted into whole-raster arrays; ``fields`` name -> (fill,
    dtype, extra trailing shape)."""
    out = {name: np.full((raster.height, raster.width, *shape), fill, dtype)
           for name, (fill, dtype, shape) in fields.items()}
    for tile_id in tile_ids:
        with np.load(block_path(ctx.out, stage, tile_id)) as block:
            row, col = int(block["row"]), int(block["col"])
            for name in fields:
                data = block[name]
                if data.size:
                    out[name][row:row + data.shape[0], col:col + data.shape[1]] = data
    return out


def _preview(image: np.ndarray) -> np.ndarray:
    """``image`` shrunk (area average) so its longer side is at most PREVIEW_MAX_PX."""
    import cv2

    height, width = image.shape[:2]
    scale = PREVIEW_MAX_PX / max(height, width, 1)
    if scale >= 1:
        return image
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def dsm_mosaic_task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Paste the tiles' DSM blocks, fill holes up to ``dsm.fill_max_cells`` and write
    ``OUT/dsm.tif``, its hillshade preview and the filled array for the orthophoto."""
    from fusion.dsm import fill_holes, hillshade
    from pipeline.image_io import write_png
    from pipeline.io.geotiff import write_cog

    def work(store):
        plan = raster_plan(ctx)
        heights = _mosaic(ctx, plan.raster, "dsm", tile_ids,
                          {"heights": (np.nan, np.float32, ())})["heights"]
        filled = fill_holes(heights, ctx.config.dsm.fill_max_cells).astype(np.float32)
        out = Path(ctx.out)
        products = ctx.products
        tags = {**_tags(ctx, "dsm"), "D2HC_PERCENTILE": str(ctx.config.dsm.percentile)}
        if plan.gsd_m is not None:
            tags["D2HC_GSD_M"] = repr(plan.gsd_m)
        write_cog(out / DSM_FILE, np.where(np.isfinite(filled), filled, DSM_NODATA)
                  .astype(np.float32), plan.raster, products.crs_wkt, nodata=DSM_NODATA,
                  tags=tags)
        write_png(out / DSM_PREVIEW, _preview(hillshade(filled, plan.raster.cell_m)))
        _save_array(out / RASTER_DIR / DSM_FILLED, filled)
        finite = np.isfinite(filled)
        return {"cells": int(finite.sum()), "filled_cells": int(finite.sum()
                                                                - np.isfinite(heights).sum()),
                "cell_m": plan.raster.cell_m, "width": plan.raster.width,
                "height": plan.raster.height}

    return _run_keyed("dsm", MOSAIC_KEY, ctx, work)


# --- ortho ------------------------------------------------------------------------------------
def _camera(store: RunStore, scene, v: int) -> tuple:
    """(K, cam_from_world, image, filtered depth) of view ``v``: what ``fusion.ortho`` takes."""
    from pipeline.image_io import read_image

    view = scene.views[v]
    return view.K, view.cam_from_world, read_image(view), store.read("filtered_depth", v)


def _cell_points(ctx: RunContext, heights: np.ndarray, centres: np.ndarray):
    """(valid (h, w) bool, (n, 3) scene points) of the DSM cells with a height."""
    valid = np.isfinite(heights)
    product = np.concatenate([centres[valid], heights[valid][:, None]], axis=1)
    return valid, ctx.products.to_world(product)


def ortho_gains_task(ctx: RunContext, views: tuple[int, ...], *after) -> TaskReport:
    """The exposure gain of each view, once for the whole scene (so that every tile divides out
    the same gains and tiles match at their borders): ``fusion.ortho.estimate_view_gains`` on
    an even subsample of the filled DSM's cells, reading one view at a time. Ones without
    ``ortho.exposure_correction``."""
    from fusion.ortho import estimate_view_gains

    def work(store):
        config = ctx.config.ortho
        gains = np.ones((store.shape[0], 3))
        if config.exposure_correction and views:
            raster = raster_plan(ctx).raster
            stride = max(1, int(np.ceil(np.sqrt(raster.width * raster.height
                                                / config.exposure_sample_cells))))
            dsm = np.load(Path(ctx.out) / RASTER_DIR / DSM_FILLED, mmap_mode="r")
            _, points = _cell_points(ctx, np.asarray(dsm[::stride, ::stride], np.float64),
                                     raster.centres()[::stride, ::stride])
            scene = worker_scene(ctx)
            up = ctx.products.ground.up_world
            gains[list(views)] = estimate_view_gains(
                points, (_camera(store, scene, v) for v in views), up, config)
        _save_array(Path(ctx.out) / RASTER_DIR / ORTHO_GAINS, gains)
        return {"views": len(views)}

    return _run_keyed("ortho", GAINS_KEY, ctx, work)


def ortho_view_sets(ctx: RunContext, store: RunStore, scene, plan: TilePlan
                    ) -> dict[str, tuple[int, ...]]:
    """Per tile id of ``plan``, the views that may see a cell of its core: those whose filtered
    points' ground bounds reach its halo of two cells plus the depth tolerance at the deepest
    depth (how far a view's surface can lie from a cell it sees; ``assign_views_to_tiles``).
    A view that sees none of a tile's cells only costs its reading there."""
    depths = [scene.views[v].depth_max or 0.0 for v in plan.views]
    margin = (2 * plan.raster.cell_m
              + 2 * ctx.config.ortho.depth_tolerance * max(depths, default=0.0))
    bounds = np.stack([store.read("ground_bounds", v) for v in plan.views])
    assignment = assign_views_to_tiles(dataclasses.replace(plan.grid, halo_m=margin), bounds)
    return {t.id: tuple(int(plan.views[i]) for i in assignment.views_of_tile(t.index))
            for t in plan.tiles}


def ortho_task(ctx: RunContext, tile_id: str, views: tuple[int, ...], *after) -> TaskReport:
    """The orthophoto cells of tile ``tile_id``: each filled DSM cell's point coloured from
    those of ``views`` (``ortho_view_sets``) that see it (``fusion.ortho``; visibility from
    their filtered depth), with the scene's exposure gains."""
    from fusion.ortho import ortho_colors

    def work(store):
        plan = raster_plan(ctx)
        sub = tile_raster(ctx, plan, tile_id)
        row, col = _block_offset(plan.raster, sub)
        if sub is None:
            rgba, seen = np.zeros((0, 0, 4), np.uint8), np.zeros((0, 0), np.uint16)
        else:
            dsm = np.load(Path(ctx.out) / RASTER_DIR / DSM_FILLED, mmap_mode="r")
            heights = np.asarray(dsm[row:row + sub.height, col:col + sub.width], np.float64)
            valid, points = _cell_points(ctx, heights, sub.centres())
            scene = worker_scene(ctx)
            gains = np.load(Path(ctx.out) / RASTER_DIR / ORTHO_GAINS)
            up = ctx.products.ground.up_world
            result = ortho_colors(points, [_camera(store, scene, v) for v in views], up,
                                  ctx.config.ortho, view_gain=gains[list(views)])
            rgba = np.zeros((sub.height, sub.width, 4), np.uint8)
            seen = np.zeros((sub.height, sub.width), np.uint16)
            rgba[valid], seen[valid] = result.rgba, result.num_views
        _save_block(block_path(ctx.out, "ortho", tile_id), rgba=rgba, num_views=seen,
                    row=row, col=col)
        return {"cells": int((rgba[..., 3] > 0).sum())}

    return _run_keyed("ortho", tile_id, ctx, work)


def ortho_mosaic_task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Paste the tiles' orthophoto blocks into ``OUT/ortho.tif`` (RGBA), its preview and the
    coverage map."""
    from pipeline.image_io import write_png
    from pipeline.io.geotiff import write_cog

    def work(store):
        plan = raster_plan(ctx)
        mosaic = _mosaic(ctx, plan.raster, "ortho", tile_ids,
                         {"rgba": (0, np.uint8, (4,)), "num_views": (0, np.uint16, ())})
        out = Path(ctx.out)
        products = ctx.products
        write_cog(out / ORTHO_FILE, np.moveaxis(mosaic["rgba"], -1, 0), plan.raster,
                  products.crs_wkt, tags=_tags(ctx, "ortho"))
        write_png(out / ORTHO_PREVIEW, _preview(mosaic["rgba"]))
        _save_array(out / RASTER_DIR / COVERAGE, mosaic["num_views"])
        return {"cells": int((mosaic["rgba"][..., 3] > 0).sum())}

    return _run_keyed("ortho", MOSAIC_KEY, ctx, work)


# --- report -----------------------------------------------------------------------------------
def report_task(ctx: RunContext, *after) -> TaskReport:
    """``OUT/report.html`` (``pipeline.report``)."""
    from pipeline.report import write_report

    return _run_keyed("report", "run", ctx, lambda store: {"path": str(write_report(ctx.out))})
