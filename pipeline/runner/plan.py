"""What a run does, as data: tasks (key, stage, items, function, arguments, dependencies).

Planning is separate from execution (``pipeline.runner.execute``): the same task list runs in
this process one task after another, or on a Dask cluster. A task's function is a stage
function of ``pipeline.runner.stages``; it is called as ``func(*args, *dependency_reports)``
and returns a ``TaskReport`` (``pipeline.runner.tasks``). Tasks carry view indices, tile ids and paths, never arrays.

The view stages are planned from the scene and what the store has done (``plan_view_stages``);
the tile-keyed stages only once the tile stage has cut the ground into tiles
(``plan_fuse``, ``plan_merge``, ``plan_rasters``), and the report last.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence

from pipeline.runner import raster_stages, stages
from pipeline.runner.raster_stages import GAINS_KEY, MOSAIC_KEY
from pipeline.runner.tasks import RunContext, Task
from pipeline.scene import Scene


def run_token() -> str:
    """A short random suffix that keeps this run's task keys apart from other runs' on a
    shared scheduler."""
    return uuid.uuid4().hex[:8]


def _batches(views: Sequence[int], size: int) -> list[tuple[int, ...]]:
    views = sorted(views)
    return [tuple(views[i:i + size]) for i in range(0, len(views), size)]


def _key(stage: str, first, token: str) -> str:
    label = f"{first:06d}" if isinstance(first, int) else str(first)
    return f"{stage}-{label}-{token}"


def plan_verify(ctx: RunContext, stage: str, views: Sequence[int], token: str,
                views_per_task: int = 64) -> list[Task]:
    """Tasks reading back the chunks of ``views`` marked done in ``stage`` (drop damaged ones)."""

    return [Task(_key(f"verify_{stage}", b[0], token), f"verify_{stage}", b, stages.verify_task,
                 (ctx, stage, b)) for b in _batches(views, views_per_task)]


def plan_view_stages(ctx: RunContext, scene: Scene, infer_views: Sequence[int],
                     filter_views: Sequence[int], token: str) -> list[Task]:
    """Infer tasks for ``infer_views`` and filter tasks for ``filter_views``, in dependency order.

    A filter task waits for the infer tasks of its views and of their first
    ``filter.num_neighbors`` neighbours that this plan computes; views inferred
    earlier are read from the store. A filter task runs as soon as it can (higher priority), so
    filtering keeps up with inference. Infer tasks ask for the resource GPU=1 when
    ``cluster.use_gpu``.
    """

    cfg = ctx.config
    resources = {"GPU": 1} if cfg.cluster.use_gpu else None
    tasks, infer_task_of = [], {}
    for batch in _batches(infer_views, cfg.cluster.infer_views_per_task):
        task = Task(_key("infer", batch[0], token), "infer", batch, stages.infer_task,
                    (ctx, batch), resources=resources)
        tasks.append(task)
        infer_task_of.update({v: task.key for v in batch})
    for batch in _batches(filter_views, cfg.cluster.filter_views_per_task):
        needed = set(batch)
        for v in batch:
            needed.update(scene.neighbor_indices(v, cfg.filter.num_neighbors))
        deps = tuple(sorted({infer_task_of[v] for v in needed if v in infer_task_of}))
        tasks.append(Task(_key("filter", batch[0], token), "filter", batch, stages.filter_task,
                          (ctx, batch), deps, priority=1))
    return tasks


def plan_tile(ctx: RunContext, token: str) -> list[Task]:
    """The single tile task (cuts the ground plane, assigns views, writes ``tiles.json``)."""

    return [Task(_key("tile", "run", token), "tile", ("run",), stages.tile_task, (ctx,))]


def plan_fuse(ctx: RunContext, tile_plan, tiles: Sequence, token: str) -> list[Task]:
    """One fuse task per ``tiles`` entry (``TileEntry``) of ``tile_plan``."""

    grid = tile_plan.grid.to_dict()
    return [Task(_key("fuse", t.id, token), "fuse", (t.id,), stages.fuse_task,
                 (ctx, t.index, t.id, t.views, grid)) for t in tiles]


def plan_merge(ctx: RunContext, tile_plan, token: str) -> list[Task]:
    """The merge task: every tile of ``tile_plan`` in plan order into the merged PLY."""

    return [Task(_key("merge", "run", token), "merge", ("run",), stages.merge_task,
                 (ctx, tuple(t.id for t in tile_plan.tiles)))]


def plan_rasters(ctx: RunContext, stage: str, tile_plan, tiles: Sequence, gains: bool,
                 token: str, views_of: dict | None = None) -> list[Task]:
    """Tasks of a raster stage ("dsm" or "ortho"): (ortho, with ``gains``) the scene's exposure
    gains first, one task per ``tiles`` entry after them (ortho: reading the views
    ``views_of[tile id]``), then the mosaic of every tile of ``tile_plan`` after those."""
    tasks, first = [], ()
    if stage == "ortho" and gains:
        views = tuple(v for t in tile_plan.tiles for v in t.views)
        tasks.append(Task(_key(stage, GAINS_KEY, token), stage, (GAINS_KEY,),
                          raster_stages.ortho_gains_task, (ctx, tuple(sorted(set(views))))))
        first = (tasks[0].key,)
    tile_func = raster_stages.dsm_task if stage == "dsm" else raster_stages.ortho_task
    tiles = [Task(_key(stage, t.id, token), stage, (t.id,), tile_func,
                  (ctx, t.id) if stage == "dsm" else (ctx, t.id, views_of[t.id]), first)
             for t in tiles]
    mosaic_func = (raster_stages.dsm_mosaic_task if stage == "dsm"
                   else raster_stages.ortho_mosaic_task)
    mosaic = Task(_key(stage, MOSAIC_KEY, token), stage, (MOSAIC_KEY,), mosaic_func,
                  (ctx, tuple(t.id for t in tile_plan.tiles)), first + tuple(t.key for t in tiles))
    return tasks + tiles + [mosaic]


def plan_report(ctx: RunContext, token: str) -> list[Task]:
    """The report task (``OUT/report.html``)."""

    return [Task(_key("report", "run", token), "report", ("run",), raster_stages.report_task,
                 (ctx,))]
