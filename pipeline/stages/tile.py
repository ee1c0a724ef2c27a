"""The tile stage: one task cuts the ground plane under the filtered views into tiles and
assigns each view to the tiles its points reach (``tiling.layout``), writing ``OUT/tiles.json``.

Key: "run". With the DSM on, the tile edges lie on the raster's cell edges and the plan holds
the raster (its cell: ``dsm.cell_m`` or ``dsm.gsd_multiple`` x the views' median ground sample
distance). Fingerprint ``config/tile``: tile, and dsm.enabled, dsm.cell_m, dsm.gsd_multiple.
The plan is made of the views the filter holds: when they change, the stage is done again.
Their bounds, counts and median depths come from what this run's filter tasks reported
(``FilteredViews``); only views filtered in an earlier run are read from the store.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.run_folder import (RASTER_DIR, TILE_DIR, TILE_PLAN_FILE, TileEntry, TilePlan,
                                 raster_product_names, read_tile_plan, write_tile_plan)
from pipeline.run_location import run_location
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import task_report, worker_scene
from tiling import GroundFrame
from tiling.layout import layout_tiles, median_gsd_m, raster_cell_m

log = logging.getLogger("pipeline.stages")


def plan(run: PlanContext) -> list[Task]:
    """The tile task, unless the plan is done and made of the views the filter holds now."""
    store = run.store
    if store.is_done("tile", "run"):
        tile_plan = read_tile_plan(run.ctx.out)
        if tile_plan is not None and list(tile_plan.views) == store.done_keys("filter"):
            return []
        log.info("the tile plan does not match the filtered views: tiling again")
        store.forget("tile", "run")
    return [Task(task_key("tile", "run", run.token), "tile", ("run",), task,
                 (run.ctx, FilteredViews.of(run.filtered)))]


@dataclass(frozen=True)
class FilteredViews:
    """What the filter tasks of this run reported of their views (the numbers they wrote to
    the store and their markers): the tile plan reads only the other views' (at 10,000 views,
    20,000 chunk files and 1.3 s of the tile task, and 10,000 markers with the DSM on).

    ``views`` (N,) int64 ascending; ``bounds`` (N, 4) float64 ground u0 v0 u1 v1 (NaN: no
    point); ``counts`` (N,) int64 points; ``median_depths`` (N,) float64 (NaN: none kept).
    """

    views: np.ndarray
    bounds: np.ndarray
    counts: np.ndarray
    median_depths: np.ndarray

    @classmethod
    def of(cls, rows) -> FilteredViews:
        """From ``PlanContext.filtered`` (rows ``(view, u0, v0, u1, v1, num_points,
        median_depth)``); a view reported twice keeps its last row."""
        table = np.array(rows, dtype=np.float64).reshape(-1, 7)
        views = table[:, 0].astype(np.int64)
        order = np.argsort(views, kind="stable")
        views, table = views[order], table[order]
        last = np.append(views[1:] != views[:-1], True) if len(views) else np.zeros(0, bool)
        views, table = views[last], table[last]
        return cls(views, table[:, 1:5], table[:, 5].astype(np.int64), table[:, 6])

    def _index(self, views: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(where each of ``views`` is in ``self.views``, whether it is there)."""
        if not len(self.views):
            return np.zeros(len(views), np.int64), np.zeros(len(views), bool)
        at = np.minimum(np.searchsorted(self.views, views), len(self.views) - 1)
        return at, self.views[at] == views

    def bounds_and_counts(self, store, views: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(len(views), 4) ground bounds and (len(views),) point counts of ``views``: those
        known here, the others read from ``store`` (one read per array)."""
        views = np.asarray(views, dtype=np.int64)
        at, known = self._index(views)
        bounds = np.empty((len(views), 4))
        counts = np.empty(len(views), dtype=np.int64)
        bounds[known], counts[known] = self.bounds[at[known]], self.counts[at[known]]
        others = views[~known].tolist()
        if others:
            bounds[~known] = store.read_views("ground_bounds", others).reshape(-1, 4)
            counts[~known] = store.read_views("num_points", others).astype(np.int64).reshape(-1)
        return bounds, counts

    def median_depths_of(self, store, views: list[int]) -> list[float | None]:
        """The median kept depth of each of ``views``: known here, else from its filter marker
        (None for none kept)."""
        at, known = self._index(np.asarray(views, dtype=np.int64))
        depths = []
        for v, i, hit in zip(views, at.tolist(), known.tolist()):
            if hit:
                depth = float(self.median_depths[i])
                depths.append(None if np.isnan(depth) else depth)
            else:
                depths.append((store.done_record("filter", v) or {}).get("median_depth"))
        return depths


def _view_depths(store, scene, views, filtered: FilteredViews) -> list[float | None]:
    """Per view, its median kept depth (``FilteredViews.median_depths_of``; the middle of the
    depth range for views filtered by an older d2hc; None without either)."""
    depths = []
    for v, depth in zip(views, filtered.median_depths_of(store, views)):
        view = scene.views[v]
        if depth is None and view.depth_min and view.depth_max:
            depth = 0.5 * (view.depth_min + view.depth_max)
        depths.append(depth)
    return depths


def make_tile_plan(ctx: RunContext, store, filtered: FilteredViews | None = None) -> TilePlan:
    """The tile plan of the views the filter stage holds (their bounds, point counts and, with
    the DSM, median depths: ``filtered``'s, the others' read from the store)."""
    views = store.done_keys("filter")
    filtered = filtered or FilteredViews.of([])
    bounds, counts = filtered.bounds_and_counts(store, views)
    # views whose filter kept no point have no bounds (NaN): they shape no tile
    with_points = (counts > 0) & np.isfinite(bounds).all(axis=1)
    if not with_points.any():
        return TilePlan(None, (), tuple(views), 0)
    kept = np.flatnonzero(with_points)
    gsd = cell = None
    if ctx.config.dsm.enabled:
        scene = worker_scene(ctx)
        shaping = [views[i] for i in kept]
        gsd = median_gsd_m(_view_depths(store, scene, shaping, filtered),
                           [scene.views[v].K for v in shaping])
        dsm = ctx.config.dsm
        cell = raster_cell_m(dsm.cell_m, dsm.gsd_multiple, gsd)
    layout = layout_tiles(GroundFrame.from_dict(ctx.ground_frame), ctx.config.tile.tiling(),
                          bounds[kept], counts[kept], ctx.config.fuse.voxel_size_m,
                          ctx.products, cell)
    tiles = []
    for t, members in enumerate(layout.members):
        if len(members):
            own = kept[members]
            tiles.append(TileEntry(t, layout.grid.tile_id(t), tuple(int(views[i]) for i in own),
                                   int(counts[own].sum())))
    return TilePlan(layout.grid, tuple(tiles), tuple(views), int(counts.sum()), layout.raster,
                    gsd)


def task(ctx: RunContext, filtered: FilteredViews | None, *after) -> TaskReport:
    """Write ``OUT/tiles.json`` (``filtered``'s views as given, the others read) and
    drop the tile files and raster blocks of an earlier plan."""
    started, clock = time.time(), time.perf_counter()
    store = ctx.store()
    if store.is_done("tile", "run"):
        return task_report("tile", "tile", started, clock, skipped=("run",))
    tile_plan = make_tile_plan(ctx, store, filtered)
    write_tile_plan(ctx.out, tile_plan)
    keep = {f"{t.id}.ply" for t in tile_plan.tiles}
    location = run_location(ctx.out)
    if location.is_local:
        location.local_path(TILE_DIR).mkdir(exist_ok=True)
    for stale in location.list(TILE_DIR):
        if stale not in keep:
            location.remove(f"{TILE_DIR}/{stale}")
    remove_raster_products(ctx.out)   # made on an earlier plan's raster
    store.mark_done("tile", "run", {"num_tiles": len(tile_plan.tiles),
                                    "num_views": len(tile_plan.views),
                                    "num_points": tile_plan.num_points})
    return task_report("tile", "tile", started, clock, computed=("run",),
                       num_points=tile_plan.num_points)


def remove_raster_products(out: str) -> None:
    """Delete ``OUT/rasters`` and the DSM, orthophoto and their previews (made on an earlier
    plan's raster)."""
    location = run_location(out)
    location.remove_folder(RASTER_DIR)
    for stage in ("dsm", "ortho"):
        for name in raster_product_names(stage):
            location.remove(name)


def _outputs(out: Path, config: dict) -> list[Output]:
    return [Output(out / TILE_PLAN_FILE, "tile plan (JSON)")]


STAGE = Stage(name="tile", keyed_by="run", upstream=("filter",), plan=plan, task=task,
              config_sections=("tile",),
              config_fields={"dsm": ("enabled", "cell_m", "gsd_multiple")}, outputs=_outputs)
