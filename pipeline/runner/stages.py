"""Stage functions: what one task does on a worker (or in the driver, synchronously).

Each is a function of (context, keys) that reads its inputs from the scene's files and the run
store, writes whole, distinct outputs (a view's chunks, a tile's PLY) and then its done marker,
and returns a ``TaskReport``. Keys already marked done are skipped, so a task that runs twice
(its worker died after writing, Dask retried it elsewhere) does no harm, and two runs of the
same key write the same bytes. A per-key error (an unreadable image, say) is recorded in the
store with ``mark_failed`` and the task goes on with its other keys; only errors that concern
the whole task (the store cannot be opened) propagate to Dask.

Per worker process, the scene is read once and the depth estimator built once (module-level
caches keyed by the scene and by the model config plus the checkpoint's fingerprint).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import resource
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import torch

from fusion.backproject import view_points
from fusion.consistency import FilterResult, filter_depth
from fusion.tile_cloud import TileCloud, concat, view_part, voxel_average
from fusion.voxel import voxel_centres, voxel_index
from pipeline.disk import is_disk_error
from pipeline.fingerprint import config_fingerprint, scene_fingerprint
from pipeline.runner.tasks import RunContext, TaskReport
from pipeline.inference import relative_depth_step
from pipeline.io.atomic import write_arrays_atomic
from pipeline.run_folder import (RASTER_DIR, TILE_DIR, TileEntry, TilePlan, raster_products,
                                 tile_keys_path, tile_path, write_tile_plan)
from pipeline.scene import Scene
from pipeline.store import RunStore
from tiling import (GroundFrame, TileGrid, align_grid, assign_views_to_tiles, ground_bounds,
                    plan_tile_grid)
from tiling.raster import RasterGrid

log = logging.getLogger(__name__)

_SCENES: dict = {}
_ESTIMATORS: dict = {}
_MODEL_LOADS = 0
_CACHE_LOCK = threading.Lock()   # a worker may run several tasks at once (threads_per_worker)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _peak_rss_mb() -> float:
    """Peak resident memory of this process's own address space, MiB.

    Linux: ``VmHWM`` of /proc/self/status. Not ``ru_maxrss``: that survives ``execve``, so a
    worker spawned by a large driver process reports the driver's peak, not its own.
    """
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux, else bytes


def task_report(stage: str, key: str, started: float, clock: float, **fields) -> TaskReport:
    """The ``TaskReport`` of a task that began at ``started`` (epoch s) / ``clock`` (perf
    counter), with this worker's name, peak memory and model loads."""
    return TaskReport(stage=stage, key=key, seconds=time.perf_counter() - clock, started=started,
                      worker=_worker_name(), peak_rss_mb=_peak_rss_mb(),
                      model_loads=_MODEL_LOADS, **fields)


def worker_scene(ctx: RunContext) -> Scene:
    """The run's scene, read once per process; RuntimeError when it changed on disk."""
    from pipeline.readers import read_scene

    section = ctx.config.scene
    key = (ctx.scene_path, ctx.work_dir, section, ctx.scene_fingerprint)
    with _CACHE_LOCK:
        if key not in _SCENES:
            scene = read_scene(ctx.scene_path, work_dir=ctx.work_dir,
                               max_size=section.max_size_px, multiple=section.size_multiple)
            if scene_fingerprint(scene) != ctx.scene_fingerprint:
                raise RuntimeError(f"scene {ctx.scene_path} changed on disk since the run started "
                                   "(its cameras, sizes or pairs differ); start the run again")
            _SCENES.clear()
            _SCENES[key] = scene
        return _SCENES[key]


def worker_estimator(ctx: RunContext):
    """The ``DepthInferencer`` of the run's model config and checkpoint, built once per process.

    Its torch threads are the process's current setting (the worker plugin of
    ``pipeline.runner.cluster`` sets them), so building it changes nothing else.
    """
    global _MODEL_LOADS
    from pipeline.inference import DepthInferencer

    model = ctx.config.model
    key = (config_fingerprint(dataclasses.replace(model, torch_threads=0)),
           ctx.checkpoint_fingerprint)
    with _CACHE_LOCK:
        if key not in _ESTIMATORS:
            _ESTIMATORS.clear()
            _ESTIMATORS[key] = DepthInferencer(dataclasses.replace(
                model, torch_threads=model.torch_threads or torch.get_num_threads()))
            _MODEL_LOADS += 1
        return _ESTIMATORS[key]


# --- infer ------------------------------------------------------------------------------------
def infer_task(ctx: RunContext, views: tuple[int, ...], *after) -> TaskReport:
    """Depth and probability of ``views`` into the store (arrays ``depth``, ``prob``)."""
    started, clock = time.time(), time.perf_counter()
    store, scene = RunStore(ctx.out), worker_scene(ctx)
    computed, skipped, failed = [], [], []
    todo = [v for v in views if not store.is_done("infer", v)]
    skipped = [v for v in views if v not in todo]
    estimator = worker_estimator(ctx) if todo else None
    view_clock = time.perf_counter()
    for v, result in estimator.infer_views(scene, todo) if todo else ():
        try:
            if isinstance(result, Exception):
                raise result
            depth, prob = result
            store.write_view("infer", v, depth=depth, prob=prob,
                             info={"label": scene.views[v].name,
                                   "seconds": round(time.perf_counter() - view_clock, 4)})
            computed.append(v)
        except Exception as exc:  # recorded per view, the others go on
            if is_disk_error(exc):
                raise      # not the view's fault: the run stops and says so
            log.warning("infer of view %s failed: %s", scene.views[v].name, exc)
            store.mark_failed("infer", v, exc, label=scene.views[v].name)
            failed.append(v)
        view_clock = time.perf_counter()
    return task_report("infer", f"infer-{views[0]}", started, clock, computed=tuple(computed),
                   skipped=tuple(skipped), failed=tuple(failed))


# --- filter -----------------------------------------------------------------------------------
def _empty_filter(height: int, width: int) -> FilterResult:
    zeros = torch.zeros((height, width))
    return FilterResult(mask=torch.zeros((height, width), dtype=torch.bool), fused_depth=zeros,
                        c_geo=zeros, num_consistent=torch.zeros((height, width), dtype=torch.int32))


def _view_filter_config(ctx: RunContext, scene: Scene, v: int, depth: torch.Tensor):
    """The filter config of view ``v``: with ``dynamic_depth_steps``, lambda = 1 / (that many
    relative hypothesis steps at the view's median depth)."""
    cfg = ctx.config.filter
    if cfg.dynamic_depth_steps is None:
        return cfg
    valid = depth[depth > 0]
    if not len(valid):
        return cfg
    step = relative_depth_step(scene, v, ctx.config.model, float(valid.median()))
    return dataclasses.replace(cfg, dynamic_lambda=1.0 / (cfg.dynamic_depth_steps * step))


def filter_view(ctx: RunContext, store: RunStore, scene: Scene, v: int) -> tuple[dict, list[int]]:
    """Filter view ``v`` against its neighbours whose depth the store holds.

    Returns (the filter stage's arrays for ``v``, the neighbours left out for lack of depth).
    """
    cfg, view = ctx.config.filter, scene.views[v]
    if not store.is_done("infer", v):
        raise RuntimeError(f"view {view.name} has no depth map (its infer failed; see the infer "
                           "failures)")
    neighbours = scene.neighbor_indices(v, cfg.num_neighbors)
    usable = [j for j in neighbours if store.is_done("infer", j)]
    missing = [j for j in neighbours if j not in usable]
    depth = torch.from_numpy(store.read("depth", v))
    prob = torch.from_numpy(store.read("prob", v))
    if usable:
        sources = []
        for j in usable:
            src = store.read("depth", j)
            if cfg.mask_sources_by_prob:
                src = np.where(store.read("prob", j) >= cfg.prob_thresh, src, 0.0).astype(np.float32)
            sources.append(torch.from_numpy(src))
        result = filter_depth(depth, prob, view.K, view.cam_from_world, torch.stack(sources),
                              np.stack([scene.views[j].K for j in usable]),
                              np.stack([scene.views[j].cam_from_world for j in usable]),
                              _view_filter_config(ctx, scene, v, depth))
    else:
        result = _empty_filter(*depth.shape)
    points = view_points(result, view.K, view.cam_from_world).points.numpy()
    frame = GroundFrame.from_dict(ctx.ground_frame)
    arrays = {"filtered_depth": result.fused_depth.numpy(), "mask": result.mask.numpy(),
              "c_geo": result.c_geo.numpy(),
              "num_consistent": result.num_consistent.clamp(0, 255).to(torch.uint8).numpy(),
              "ground_bounds": ground_bounds(frame, points), "num_points": np.int64(len(points))}
    return arrays, missing


def filter_task(ctx: RunContext, views: tuple[int, ...], *after) -> TaskReport:
    """Consistency-filter ``views`` (arrays filtered_depth, mask, c_geo, num_consistent, ground
    bounds and point count); the done marker lists the neighbours that had no depth and holds
    the median depth of the kept pixels (None when none is kept)."""
    started, clock = time.time(), time.perf_counter()
    store, scene = RunStore(ctx.out), worker_scene(ctx)
    computed, skipped, failed, points = [], [], [], 0
    for v in views:
        if store.is_done("filter", v):
            skipped.append(v)
            continue
        try:
            arrays, missing = filter_view(ctx, store, scene, v)
            kept = arrays["filtered_depth"][arrays["mask"]]
            store.write_view("filter", v, info={
                "label": scene.views[v].name, "missing_neighbors": missing,
                "median_depth": float(np.median(kept)) if len(kept) else None}, **arrays)
            computed.append(v)
            points += int(arrays["num_points"])
        except Exception as exc:
            if is_disk_error(exc):
                raise
            log.warning("filter of view %s failed: %s", scene.views[v].name, exc)
            store.mark_failed("filter", v, exc, label=scene.views[v].name)
            failed.append(v)
    return task_report("filter", f"filter-{views[0]}", started, clock, computed=tuple(computed),
                   skipped=tuple(skipped), failed=tuple(failed), num_points=points)


# --- verify -----------------------------------------------------------------------------------
def verify_task(ctx: RunContext, stage: str, views: tuple[int, ...], *after) -> TaskReport:
    """Read back the chunks of ``views`` marked done in ``stage``; damaged views lose their
    marker (reported as failed) and are redone by the plan that follows."""
    started, clock = time.time(), time.perf_counter()
    store = RunStore(ctx.out)
    damaged = tuple(v for v in views if not store.is_done(stage, v, verify=True))
    ok = tuple(v for v in views if v not in damaged)
    return task_report(f"verify_{stage}", f"verify-{stage}-{views[0]}", started, clock,
                   computed=ok, failed=damaged)


# --- tile -------------------------------------------------------------------------------------
def median_gsd_m(store: RunStore, scene: Scene, views) -> float | None:
    """The median ground sample distance of ``views``: median kept depth / focal length (the
    middle of the depth range for views filtered by an older d2hc); None when none has one."""
    gsds = []
    for v in views:
        view = scene.views[v]
        depth = (store.done_record("filter", v) or {}).get("median_depth")
        if depth is None and view.depth_min and view.depth_max:
            depth = 0.5 * (view.depth_min + view.depth_max)
        if depth:
            gsds.append(depth / (0.5 * (view.K[0, 0] + view.K[1, 1])))
    return float(np.median(gsds)) if gsds else None


def raster_cell_m(ctx: RunContext, gsd_m: float | None) -> float:
    """The DSM cell: ``dsm.cell_m``, else ``dsm.gsd_multiple`` x the views' median ground
    sample distance ``gsd_m``, rounded to two significant digits."""
    dsm = ctx.config.dsm
    if dsm.cell_m is not None:
        return float(dsm.cell_m)
    if gsd_m is None:
        raise ValueError("dsm: no view has a depth to take the ground sample distance from; "
                         "set dsm.cell_m")
    return float(f"{dsm.gsd_multiple * gsd_m:.2g}")


def make_tile_plan(ctx: RunContext, store: RunStore) -> TilePlan:
    """Grid and view-to-tile assignment from the bounds of the views the filter stage holds.

    With the DSM on, the tile edges lie on the edges of the raster's cells (``align_grid``) and
    the plan holds the raster (the cells covering the views' bounds, in product coordinates)
    and the views' median ground sample distance.
    """
    views = store.done_keys("filter")
    bounds = np.stack([store.read("ground_bounds", v) for v in views]) if views \
        else np.zeros((0, 4))
    counts = np.array([int(store.read("num_points", v)) for v in views], dtype=np.int64)
    with_points = (counts > 0) & np.isfinite(bounds).all(axis=1)
    if not with_points.any():
        return TilePlan(None, (), tuple(views), 0)
    frame = GroundFrame.from_dict(ctx.ground_frame)
    # views whose filter kept no point have no bounds (NaN): they shape no tile
    grid = plan_tile_grid(frame, ctx.config.tile.tiling(), bounds[with_points], counts[with_points])
    raster = gsd = None
    if ctx.config.dsm.enabled:
        products = ctx.products
        gsd = median_gsd_m(store, worker_scene(ctx), [v for v, w in zip(views, with_points) if w])
        cell = raster_cell_m(ctx, gsd)
        grid = align_grid(grid, cell, products.offset[:2])
        kept = bounds[with_points]
        union = np.concatenate([kept[:, :2].min(axis=0), kept[:, 2:].max(axis=0)])
        raster = RasterGrid.covering(products.uv_to_xy(union), cell)
    bounds = np.where(with_points[:, None], bounds, np.nan)
    voxel = ctx.config.fuse.voxel_size_m
    if voxel is not None:   # a point goes to the tile of its voxel's centre, up to a voxel away
        bounds = bounds + np.array([-voxel, -voxel, voxel, voxel])
    assignment = assign_views_to_tiles(grid, bounds)
    tiles = []
    for t in range(grid.num_tiles):
        members = assignment.views_of_tile(t)
        if len(members):
            tiles.append(TileEntry(t, grid.tile_id(t), tuple(int(views[i]) for i in members),
                                   int(counts[members].sum())))
    return TilePlan(grid, tuple(tiles), tuple(views), int(counts.sum()), raster, gsd)


def tile_task(ctx: RunContext, *after) -> TaskReport:
    """Write ``OUT/tiles.json`` and drop the tile files and raster products of an earlier plan."""
    started, clock = time.time(), time.perf_counter()
    store = RunStore(ctx.out)
    if store.is_done("tile", "run"):
        return task_report("tile", "tile", started, clock, skipped=("run",))
    plan = make_tile_plan(ctx, store)
    write_tile_plan(ctx.out, plan)
    keep = {f"{t.id}.ply" for t in plan.tiles}
    folder = Path(ctx.out) / TILE_DIR
    folder.mkdir(exist_ok=True)
    for stale in folder.iterdir():
        if stale.name not in keep:
            stale.unlink()
    remove_raster_products(ctx.out)   # made on an earlier plan's raster
    store.mark_done("tile", "run", {"num_tiles": len(plan.tiles), "num_views": len(plan.views),
                                    "num_points": plan.num_points})
    return task_report("tile", "tile", started, clock, computed=("run",), num_points=plan.num_points)


def remove_raster_products(out: str) -> None:
    """Delete ``OUT/rasters`` and the DSM, orthophoto and their previews."""
    shutil.rmtree(Path(out) / RASTER_DIR, ignore_errors=True)
    for stage in ("dsm", "ortho"):
        for path in raster_products(out, stage):
            path.unlink(missing_ok=True)


# --- fuse -------------------------------------------------------------------------------------
def _tile_cloud(ctx: RunContext, store: RunStore, scene: Scene, grid: TileGrid, tile: int,
                views: tuple[int, ...]) -> TileCloud:
    """The fused cloud of ``tile``: the points of ``views`` in its core, in merge-key order
    (``fusion.tile_cloud``). With voxels, a point belongs to the tile holding its voxel's centre,
    and each voxel becomes one point."""
    from pipeline.image_io import read_image

    fuse = ctx.config.fuse
    parts, voxels = [], []
    for v in sorted(views):
        view = scene.views[v]
        a = store.read_view("filter", v)
        result = FilterResult(mask=torch.from_numpy(a["mask"]),
                              fused_depth=torch.from_numpy(a["filtered_depth"]),
                              c_geo=torch.from_numpy(a["c_geo"]),
                              num_consistent=torch.from_numpy(a["num_consistent"].astype(np.int32)))
        colors = torch.from_numpy(read_image(view)) if fuse.colors else None
        vp = view_points(result, view.K, view.cam_from_world, colors, with_normals=fuse.normals,
                         view_index=v)
        points = vp.points.numpy()
        if fuse.voxel_size_m is not None:
            cells = voxel_index(grid.frame.to_ground(points), fuse.voxel_size_m)
            keep = grid.tile_of_uv(voxel_centres(cells, fuse.voxel_size_m)[:, :2]) == tile
            voxels.append(cells[keep])
        else:
            keep = grid.tile_of_points(points) == tile
        parts.append(view_part(vp, v, keep))
    cloud = concat(parts, fuse.colors, fuse.normals)
    if fuse.voxel_size_m is not None and voxels:
        cloud = voxel_average(cloud, np.concatenate(voxels))
    return cloud


def _ply_cloud(ctx: RunContext, cloud: TileCloud):
    """The ``PlyCloud`` written for ``cloud``: its points in file coordinates (the scene's world
    offset added back), its columns, the confidences when ``fuse.confidences``, and always the
    reference view of each point (``view``)."""
    from pipeline.io.ply import PlyCloud

    attributes = ({"c_geo": cloud.c_geo, "num_consistent": cloud.num_consistent}
                  if ctx.config.fuse.confidences else {})
    attributes["view"] = cloud.view
    offset = ctx.products.world_offset
    return PlyCloud(points=cloud.points + offset, colors=cloud.colors, normals=cloud.normals,
                    attributes=attributes)


def fuse_task(ctx: RunContext, tile: int, tile_id: str, views: tuple[int, ...], grid: dict,
              *after) -> TaskReport:
    """Write the PLY of tile ``tile_id``: the points of ``views`` in its core (atomically)."""
    from pipeline.io.ply import write_ply

    started, clock = time.time(), time.perf_counter()
    store = RunStore(ctx.out)
    if store.is_done("fuse", tile_id):
        return task_report("fuse", tile_id, started, clock, skipped=(tile_id,))
    try:
        cloud = _tile_cloud(ctx, store, worker_scene(ctx), TileGrid.from_dict(grid), tile, views)
        path = tile_path(ctx.out, tile_id)
        path.parent.mkdir(exist_ok=True)
        write_arrays_atomic(tile_keys_path(ctx.out, tile_id), cloud.keys)
        write_ply(path, _ply_cloud(ctx, cloud))
        store.mark_done("fuse", tile_id, {"num_points": len(cloud), "num_views": len(views)})
    except Exception as exc:
        if is_disk_error(exc):
            raise
        log.warning("fuse of tile %s failed: %s", tile_id, exc)
        store.mark_failed("fuse", tile_id, exc)
        return task_report("fuse", tile_id, started, clock, failed=(tile_id,))
    return task_report("fuse", tile_id, started, clock, computed=(tile_id,), num_points=len(cloud))


# --- merge ------------------------------------------------------------------------------------
def merge_task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Merge the tile PLYs into ``OUT/<merge.file_name>`` (atomically) in the order of their
    merge keys (view, then pixel): the same bytes however the scene was cut into tiles. Then
    the LAS/LAZ clouds of ``merge.formats``, streamed from it in the products' frame; the PLY
    is removed when ``merge.formats`` does not ask for it."""
    from pipeline.io.las import ply_to_las
    from pipeline.io.ply import write_ply
    from pipeline.io.ply_merge import merge_ply_files

    started, clock = time.time(), time.perf_counter()
    store = RunStore(ctx.out)
    if store.is_done("merge", "run"):
        return task_report("merge", "merge", started, clock, skipped=("run",))
    merge = ctx.config.merge
    paths = merge.paths(ctx.out)
    try:
        if tile_ids:
            keys = [np.load(tile_keys_path(ctx.out, t), mmap_mode="r") for t in tile_ids]
            total = merge_ply_files([tile_path(ctx.out, t) for t in tile_ids], paths["ply"],
                                    comment="d2hc merged cloud", keys=keys)
        else:  # no view kept a point
            fuse = ctx.config.fuse
            write_ply(paths["ply"], _ply_cloud(ctx, TileCloud.empty(fuse.colors, fuse.normals)))
            total = 0
        products = ctx.products
        for fmt, path in paths.items():
            if fmt != "ply":
                ply_to_las(paths["ply"], path, to_product=products.from_file,
                           crs_wkt=products.crs_wkt, frame_json=products.frame_json())
        if "ply" not in merge.formats:
            paths["ply"].unlink()
        for fmt in {"laz", "las"} - set(merge.formats):     # of an earlier config
            merge.path(ctx.out, fmt).unlink(missing_ok=True)
        store.mark_done("merge", "run", {"num_points": total, "num_tiles": len(tile_ids),
                                         "files": {f: str(paths[f]) for f in merge.formats}})
    except Exception as exc:
        if is_disk_error(exc):
            raise
        store.mark_failed("merge", "run", exc)
        return task_report("merge", "merge", started, clock, failed=("run",))
    return task_report("merge", "merge", started, clock, computed=("run",), num_points=total)


def reset_worker_caches() -> None:
    """Forget the cached scene and estimator of this process (tests, benchmarks)."""
    global _MODEL_LOADS
    _SCENES.clear()
    _ESTIMATORS.clear()
    _MODEL_LOADS = 0


__all__ = ["filter_task", "filter_view", "fuse_task", "infer_task", "make_tile_plan", "merge_task",
           "reset_worker_caches", "tile_task", "verify_task", "worker_estimator", "worker_scene"]
