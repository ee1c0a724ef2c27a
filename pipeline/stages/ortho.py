"""The ortho stage: the orthophoto on the DSM's grid; the exposure gains of the whole scene,
then per tile, then the mosaic.

Keys: "gains", tile ids, "mosaic". The gains are estimated once for the scene (so that every
tile divides out the same gains and tiles match at their borders); a tile task colours each
filled DSM cell of its core from the views that see it (``fusion.ortho``); the mosaic writes,
window by window within ``cluster.mosaic_memory_mb`` (``write_ortho_mosaic``):

    OUT/ortho.tif             RGBA uint8 COG on the DSM's grid
    OUT/ortho.png             preview
    OUT/rasters/coverage.npy  (H, W) uint16 views that see each cell

It runs once the DSM's mosaic is there (not with ``ortho.enabled`` false). Fingerprint
``config/ortho``. On a resume, missing gains redo the whole stage, a mosaic whose files are
missing is redone.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from pipeline.io.raster_blocks import TileBlocks, npy_windows
from pipeline.run_folder import (COVERAGE, DSM_FILLED, ORTHO_FILE, ORTHO_GAINS, ORTHO_PREVIEW,
                                 RASTER_DIR, TilePlan, block_name, raster_product_names)
from pipeline.run_location import run_location
from pipeline.stages.rasters import (MOSAIC_KEY, MosaicBudget, Preview, block_offset,
                                     load_array, mosaic_budget, product_tags, raster_keys,
                                     raster_plan, save_array, save_block, tile_blocks,
                                     tile_raster)
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import run_keyed, worker_scene
from tiling import assign_views_to_tiles
from tiling.raster import RasterGrid

log = logging.getLogger("pipeline.stages")

GAINS_KEY = "gains"
"""Key of the ortho stage's exposure gains of the whole scene (before its tiles)."""


def plan(run: PlanContext) -> list[Task]:
    """The gains (when not done: then every tile again), the tiles without a block and the
    mosaic after them; none before the DSM's mosaic or with ``ortho.enabled`` false."""
    store, ctx = run.store, run.ctx
    tile_plan = run.tile_plan
    if (not ctx.config.ortho.enabled or tile_plan is None or tile_plan.raster is None
            or not store.is_done("dsm", MOSAIC_KEY)):
        return []
    done = set(store.done_keys("ortho"))
    pending = [t for t in tile_plan.tiles if t.id not in done]
    gains = GAINS_KEY not in done
    if gains:                       # every tile divides out the gains
        store.clear(["ortho"])
        pending = list(tile_plan.tiles)
    if not pending and MOSAIC_KEY in done:
        return []
    store.forget("ortho", MOSAIC_KEY)
    views_of = ortho_view_sets(ctx, store, run.scene, tile_plan)
    tasks, first = [], ()
    if gains:
        views = tuple(sorted({v for t in tile_plan.tiles for v in t.views}))
        tasks.append(Task(task_key("ortho", GAINS_KEY, run.token), "ortho", (GAINS_KEY,),
                          gains_task, (ctx, views)))
        first = (tasks[0].key,)
    tiles = [Task(task_key("ortho", t.id, run.token), "ortho", (t.id,), task,
                  (ctx, t.id, views_of[t.id]), first) for t in pending]
    return tasks + tiles + [Task(task_key("ortho", MOSAIC_KEY, run.token), "ortho",
                                 (MOSAIC_KEY,), mosaic_task,
                                 (ctx, tuple(t.id for t in tile_plan.tiles)),
                                 first + tuple(t.key for t in tiles))]


def _camera(store, scene, v: int) -> tuple:
    """(K, cam_from_world, image, filtered depth) of view ``v``: what ``fusion.ortho`` takes."""
    from pipeline.image_io import read_image

    view = scene.views[v]
    return view.K, view.cam_from_world, read_image(view), store.read("filtered_depth", v)


def _cell_points(ctx: RunContext, heights: np.ndarray, centres: np.ndarray):
    """(valid (h, w) bool, (n, 3) scene points) of the DSM cells with a height."""
    valid = np.isfinite(heights)
    product = np.concatenate([centres[valid], heights[valid][:, None]], axis=1)
    return valid, ctx.products.to_world(product)


def gains_task(ctx: RunContext, views: tuple[int, ...], *after) -> TaskReport:
    """The exposure gain of each view: ``fusion.ortho.estimate_view_gains`` on an even
    subsample of the filled DSM's cells, reading one view at a time. Ones without
    ``ortho.exposure_correction``."""
    from fusion.ortho import estimate_view_gains

    def work(store):
        config = ctx.config.ortho
        gains = np.ones((store.shape[0], 3))
        if config.exposure_correction and views:
            raster = raster_plan(ctx).raster
            stride = max(1, int(np.ceil(np.sqrt(raster.width * raster.height
                                                / config.exposure_sample_cells))))
            dsm = load_array(ctx.out, f"{RASTER_DIR}/{DSM_FILLED}")
            _, points = _cell_points(ctx, np.asarray(dsm[::stride, ::stride], np.float64),
                                     raster.centres()[::stride, ::stride])
            scene = worker_scene(ctx)
            up = ctx.products.ground.up_world
            gains[list(views)] = estimate_view_gains(
                points, (_camera(store, scene, v) for v in views), up, config)
        save_array(ctx.out, f"{RASTER_DIR}/{ORTHO_GAINS}", gains)
        return {"views": len(views)}

    return run_keyed("ortho", GAINS_KEY, ctx, work)


def ortho_view_sets(ctx: RunContext, store, scene, plan: TilePlan) -> dict[str, tuple[int, ...]]:
    """Per tile id of ``plan``, the views that may see a cell of its core: those whose filtered
    points' ground bounds reach its halo of two cells plus the depth tolerance at the deepest
    depth (how far a view's surface can lie from a cell it sees; ``assign_views_to_tiles``).
    A view that sees none of a tile's cells only costs its reading there."""
    depths = [scene.views[v].depth_max or 0.0 for v in plan.views]
    margin = (2 * plan.raster.cell_m
              + 2 * ctx.config.ortho.depth_tolerance * max(depths, default=0.0))
    bounds = store.read_views("ground_bounds", plan.views).reshape(-1, 4)
    assignment = assign_views_to_tiles(dataclasses.replace(plan.grid, halo_m=margin), bounds)
    return {t.id: tuple(int(plan.views[i]) for i in assignment.views_of_tile(t.index))
            for t in plan.tiles}


def task(ctx: RunContext, tile_id: str, views: tuple[int, ...], *after) -> TaskReport:
    """The orthophoto cells of tile ``tile_id``: each filled DSM cell's point coloured from
    those of ``views`` (``ortho_view_sets``) that see it (``fusion.ortho``; visibility from
    their filtered depth), with the scene's exposure gains."""
    from fusion.ortho import ortho_colors

    def work(store):
        tile_plan = raster_plan(ctx)
        sub = tile_raster(ctx, tile_plan, tile_id)
        row, col = block_offset(tile_plan.raster, sub)
        if sub is None:
            rgba, seen = np.zeros((0, 0, 4), np.uint8), np.zeros((0, 0), np.uint16)
        else:
            dsm = load_array(ctx.out, f"{RASTER_DIR}/{DSM_FILLED}")
            heights = np.asarray(dsm[row:row + sub.height, col:col + sub.width], np.float64)
            valid, points = _cell_points(ctx, heights, sub.centres())
            scene = worker_scene(ctx)
            gains = load_array(ctx.out, f"{RASTER_DIR}/{ORTHO_GAINS}")
            up = ctx.products.ground.up_world
            result = ortho_colors(points, [_camera(store, scene, v) for v in views], up,
                                  ctx.config.ortho, view_gain=gains[list(views)])
            rgba = np.zeros((sub.height, sub.width, 4), np.uint8)
            seen = np.zeros((sub.height, sub.width), np.uint16)
            rgba[valid], seen[valid] = result.rgba, result.num_views
        save_block(ctx.out, block_name("ortho", tile_id), rgba=rgba, num_views=seen,
                   row=row, col=col)
        return {"cells": int((rgba[..., 3] > 0).sum())}

    return run_keyed("ortho", tile_id, ctx, work)


ORTHO_BYTES_PER_CELL = 24
"""Peak bytes per cell of a window in the orthophoto mosaic: RGBA, coverage, the band-major
copy the COG takes and the preview's partial sums (measured with tracemalloc, rounded up)."""


def mosaic_task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Paste the tiles' orthophoto blocks into ``OUT/ortho.tif`` (RGBA), its preview and the
    coverage map, window by window (``write_ortho_mosaic``)."""

    def work(store):
        raster = raster_plan(ctx).raster
        budget = mosaic_budget(ctx)
        out = run_location(ctx.out)   # products written locally, uploaded to object storage
        with (tile_blocks(ctx, "ortho", tile_ids, {"rgba": (0, np.uint8, (4,)),
                                                   "num_views": (0, np.uint16, ())},
                          budget) as blocks,
              out.writing(ORTHO_FILE) as ortho_path, out.writing(ORTHO_PREVIEW) as preview_path,
              out.writing(f"{RASTER_DIR}/{COVERAGE}") as coverage_path):
            return write_ortho_mosaic((ortho_path, preview_path, coverage_path), blocks, raster,
                                      ctx.products.crs_wkt, product_tags(ctx, "ortho"), budget)

    return run_keyed("ortho", MOSAIC_KEY, ctx, work)


def write_ortho_mosaic(paths: tuple[Path, Path, Path], blocks: TileBlocks, raster: RasterGrid,
                       crs_wkt: str | None, tags: dict, budget: MosaicBudget) -> dict:
    """The orthophoto COG, its preview and the coverage ``.npy`` (``paths``: OUT/ortho.tif,
    OUT/ortho.png, OUT/rasters/coverage.npy or local copies of them) from the tile blocks (``rgba`` (h, w, 4) uint8, ``num_views`` (h, w) uint16), window by window; returns
    the count of cells with colour."""
    from pipeline.image_io import write_png
    from pipeline.io.geotiff import cog_writer

    preview = Preview(raster.shape, (4,))
    windows = budget.windows(raster.shape, ORTHO_BYTES_PER_CELL, 0, preview.nbytes)
    ortho_path, preview_path, coverage_path = paths
    cells = 0
    with (cog_writer(ortho_path, raster, 4, np.uint8, crs_wkt, tags=tags,
                     cache_mb=budget.gdal_cache_mb) as cog,
          npy_windows(coverage_path, raster.shape, np.uint16) as coverage):
        for window in windows:
            block = blocks.read(window)
            cog.write(np.moveaxis(block["rgba"], -1, 0), window)
            coverage.write(block["num_views"], window)
            preview.add(block["rgba"], window)
            cells += int((block["rgba"][..., 3] > 0).sum())
    write_png(preview_path, preview.image())
    return {"cells": cells}


def verify(run: PlanContext) -> list[Task]:
    """Missing gains redo the whole stage; a mosaic whose files are missing is redone."""
    store, out = run.store, run_location(run.ctx.out)
    if store.is_done("ortho", GAINS_KEY) and not out.exists(f"{RASTER_DIR}/{ORTHO_GAINS}"):
        log.warning("the orthophoto's exposure gains are missing; the orthophoto is made again")
        store.clear(["ortho"])
    products = raster_product_names("ortho")
    if store.is_done("ortho", MOSAIC_KEY) and not all(out.exists(p) for p in products):
        log.warning("the ortho products %s are missing; they are made again", ", ".join(products))
        store.forget("ortho", MOSAIC_KEY)
    return []


def _enabled(config: dict) -> bool:
    return ((config.get("dsm") or {}).get("enabled", True)
            and (config.get("ortho") or {}).get("enabled", True))


def _outputs(out: Path, config: dict) -> list[Output]:
    if not _enabled(config):
        return []
    return [Output(out / ORTHO_FILE, "orthophoto (GeoTIFF)", "product"),
            Output(out / ORTHO_PREVIEW, "orthophoto preview (PNG)", "aux"),
            Output(out / RASTER_DIR / COVERAGE, "views per orthophoto cell (NumPy)", "aux"),
            Output(out / RASTER_DIR / ORTHO_GAINS, "exposure gains per view (NumPy)")]


def _count_keys(num_views: int, tile_plan, config: dict) -> int | None:
    """One per tile plus the gains and the mosaic (0 with ``ortho.enabled`` false)."""
    keys = raster_keys(num_views, tile_plan, 2)
    return keys if keys is None or (config.get("ortho") or {}).get("enabled", True) else 0


STAGE = Stage(name="ortho", keyed_by="tile", upstream=("filter", "tile", "dsm"), plan=plan,
              task=task, verify=verify, config_sections=("ortho",), outputs=_outputs,
              count_keys=_count_keys)
