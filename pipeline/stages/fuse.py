"""The fuse stage: the fused cloud of each tile, written as ``OUT/tiles/<id>.ply`` with its
points' merge keys (``<id>.keys.npy``).

Keys: tile ids. One task per ``cluster.fuse_tiles_per_task`` tiles, consecutive in the plan
(neighbours, which share most of their views): a task reads each of its tiles' views once,
back-projects it once (colours and normals when asked) and hands its points to the tiles that
own them (``fusion.tile_cloud.TileAssembler``: a point belongs to the tile whose core holds
it, or its voxel's centre), so no point is in two tiles. Tasks run largest first (priority:
the points of the views their tiles read), so that the stage ends on small tasks instead of
one slot finishing a large one while the others wait. Fingerprint ``config/fuse``. On a
resume a tile whose PLY or keys are missing or hold another count than its marker is fused
again.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from fusion.backproject import view_points
from fusion.consistency import FilterResult
from fusion.tile_cloud import TileAssembler, TileCloud
from pipeline.disk import is_disk_error
from pipeline.run_folder import TILE_DIR, tile_keys_name, tile_name
from pipeline.run_location import run_location
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import task_report, worker_scene
from tiling import TileGrid

log = logging.getLogger("pipeline.stages")


def plan(run: PlanContext) -> list[Task]:
    """Fuse tasks for the tiles of the plan not fused yet (none before the tile stage)."""
    tile_plan = run.tile_plan
    if tile_plan is None:
        return []
    done = set(run.store.done_keys("fuse"))
    pending = [t for t in tile_plan.tiles if t.id not in done]
    if not pending:       # done, or no view kept a point (no grid)
        return []
    size = run.ctx.config.cluster.fuse_tiles_per_task
    grid = tile_plan.grid.to_dict()
    tasks = []
    for i in range(0, len(pending), size):
        group = tuple((t.index, t.id, t.views) for t in pending[i:i + size])
        tasks.append(Task(task_key("fuse", group[0][1], run.token), "fuse",
                          tuple(t[1] for t in group), task, (run.ctx, group, grid),
                          priority=sum(t.view_points for t in pending[i:i + size])))
    return tasks


def _filter_result(arrays: dict) -> FilterResult:
    return FilterResult(mask=torch.from_numpy(arrays["mask"]),
                        fused_depth=torch.from_numpy(arrays["filtered_depth"]),
                        c_geo=torch.from_numpy(arrays["c_geo"]),
                        num_consistent=torch.from_numpy(arrays["num_consistent"].astype(np.int32)))


def fuse_tiles(ctx: RunContext, store, scene, grid: TileGrid, tiles) -> tuple[dict, dict]:
    """The clouds of ``tiles`` ((index, id, views) each): ({tile id: TileCloud}, {tile id:
    the error of a view it needed that could not be read}). Each view is read, decoded and
    back-projected once, in ascending order (each cloud's merge-key order)."""
    from pipeline.image_io import read_image

    fuse = ctx.config.fuse
    assembler = TileAssembler(grid, [t[0] for t in tiles], fuse.voxel_size_m, fuse.colors,
                              fuse.normals)
    tiles_of_view: dict[int, list[int]] = {}
    for index, _, views in tiles:
        for v in views:
            tiles_of_view.setdefault(v, []).append(index)
    failed: dict[int, BaseException] = {}
    for v in sorted(tiles_of_view):
        feeds = [t for t in tiles_of_view[v] if t not in failed]
        if not feeds:
            continue
        view = scene.views[v]
        try:
            colors = torch.from_numpy(read_image(view)) if fuse.colors else None
            vp = view_points(_filter_result(store.read_view("filter", v)), view.K,
                             view.cam_from_world, colors, with_normals=fuse.normals,
                             view_index=v)
        except Exception as exc:
            if is_disk_error(exc):
                raise
            failed.update({t: exc for t in feeds})
            continue
        assembler.add_view(vp, v, feeds)
    clouds = {tile_id: assembler.cloud(index) for index, tile_id, _ in tiles
              if index not in failed}
    return clouds, {tile_id: failed[index] for index, tile_id, _ in tiles if index in failed}


def ply_cloud(ctx: RunContext, cloud: TileCloud):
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


def product_bounds(ctx: RunContext, ply) -> dict:
    """What the merge's LAS/LAZ layout needs of a tile's points (``ply``: its ``PlyCloud``):
    ``product_min`` / ``product_max`` (3,) of their product coordinates and ``max_view``, so
    that the merge need not read the merged cloud twice; empty for a tile without points or
    with a non-finite product coordinate (the merge then reads it twice)."""
    if len(ply.points) == 0:
        return {}
    product = ctx.products.from_file(ply.points)
    if not np.isfinite(product).all():
        return {}
    return {"product_min": product.min(axis=0).tolist(),
            "product_max": product.max(axis=0).tolist(),
            "max_view": int(ply.attributes["view"].max())}


def task(ctx: RunContext, tiles: tuple, grid: dict, *after) -> TaskReport:
    """Write the PLY and merge keys of each of ``tiles`` ((index, id, views) each) not done
    yet: the points of its views in its core (atomically), then its marker."""
    from pipeline.io.ply import write_ply

    started, clock = time.time(), time.perf_counter()
    store, location = ctx.store(), run_location(ctx.out)
    skipped = tuple(t[1] for t in tiles if store.is_done("fuse", t[1]))
    todo = [t for t in tiles if t[1] not in skipped]
    key = f"fuse-{tiles[0][1]}"
    if not todo:
        return task_report("fuse", key, started, clock, skipped=skipped)
    computed, failed, points = [], [], 0
    try:
        clouds, errors = fuse_tiles(ctx, store, worker_scene(ctx), TileGrid.from_dict(grid),
                                    todo)
    except Exception as exc:
        if is_disk_error(exc):
            raise
        errors, clouds = {t[1]: exc for t in todo}, {}
    for index, tile_id, views in todo:
        try:
            if tile_id in errors:
                raise errors[tile_id]
            cloud = clouds[tile_id]
            location.write_arrays(tile_keys_name(tile_id), cloud.keys)
            ply = ply_cloud(ctx, cloud)
            with location.writing(tile_name(tile_id)) as path:
                write_ply(path, ply)
            store.mark_done("fuse", tile_id, {"num_points": len(cloud), "num_views": len(views),
                                              **product_bounds(ctx, ply)})
            computed.append(tile_id)
            points += len(cloud)
        except Exception as exc:
            if is_disk_error(exc):
                raise
            log.warning("fuse of tile %s failed: %s", tile_id, exc)
            store.mark_failed("fuse", tile_id, exc)
            failed.append(tile_id)
    return task_report("fuse", key, started, clock, computed=tuple(computed), skipped=skipped,
                       failed=tuple(failed), num_points=points)


def verify(run: PlanContext) -> list[Task]:
    """Forget the tiles whose PLY or merge keys are missing or hold another count than their
    marker."""
    from pipeline.io.ply_merge import read_ply_header

    store, location = run.store, run_location(run.ctx.out)
    for tile_id in store.done_keys("fuse"):
        count = (store.done_record("fuse", tile_id) or {}).get("num_points")
        try:
            with location.reading(tile_name(tile_id)) as ply, \
                    location.reading(tile_keys_name(tile_id)) as keys:
                ok = (read_ply_header(ply).count == count
                      and np.load(keys, mmap_mode="r").shape == (count,))
        except (OSError, ValueError):
            ok = False
        if not ok:
            log.warning("tile %s: its PLY or merge keys are missing or damaged; it is fused again",
                        tile_id)
            store.forget("fuse", tile_id)
    return []


def _outputs(out, config: dict) -> list[Output]:
    return [Output(out / TILE_DIR, "fused tiles (PLY) and their merge keys")]


STAGE = Stage(name="fuse", keyed_by="tile", upstream=("tile", "filter"), plan=plan, task=task,
              verify=verify, config_sections=("fuse",), outputs=_outputs)
