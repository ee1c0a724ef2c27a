"""The filter stage: each view's depth checked against its neighbours' (``fusion.consistency``),
one task per batch of ``cluster.filter_views_per_task`` views, planned in one graph with infer
(a filter task waits for the infer tasks of its views and of their first
``filter.num_neighbors`` neighbours; views inferred earlier are read from the store).

Keys: view indices. Outputs: the store's ``filtered_depth``, ``mask``, ``c_geo``,
``num_consistent`` (V, H, W), the view's ground bounds (V, 4: u0, v0, u1, v1 of its kept
points in the ground frame; NaN without points) and point count (V,). The done marker lists
the neighbours that had no depth (the view is filtered again once they have) and holds the
median kept depth (the tile stage's ground sample distance). Fingerprint ``config/filter``:
filter, ground and scene.crs (the bounds are in the ground frame, which the CRS sets).
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from fusion.backproject import backproject
from fusion.consistency import (FilterResult, depth_steps_lambda, filter_depth,
                                median_valid_depth)
from pipeline.disk import is_disk_error
from pipeline.stages.infer import pending, verify_views
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, batches, task_key
from pipeline.stages.spec import ArraySpec, Stage
from pipeline.stages.worker import task_report, worker_scene
from tiling import GroundFrame, ground_bounds

log = logging.getLogger("pipeline.stages")


def plan(run: PlanContext) -> list[Task]:
    """Filter tasks for the views not filtered yet and those filtered without some neighbours
    (whose markers are dropped here: those neighbours' infer is retried in this run), each
    waiting for the infer tasks planned before it (``run.batch``) that compute its views or
    neighbours."""
    store, cfg = run.store, run.ctx.config
    for v in store.done_keys("filter"):
        if (store.done_record("filter", v) or {}).get("missing_neighbors"):
            store.forget("filter", v)
    infer_task_of = {v: t.key for t in run.batch if t.stage == "infer" for v in t.items}
    tasks = []
    for batch in batches(pending(run, "filter"), cfg.cluster.filter_views_per_task):
        needed = set(batch)
        for v in batch:
            needed.update(run.scene.neighbor_indices(v, cfg.filter.num_neighbors))
        deps = tuple(sorted({infer_task_of[v] for v in needed if v in infer_task_of}))
        tasks.append(Task(task_key("filter", batch[0], run.token), "filter", batch, task,
                          (run.ctx, batch), deps, priority=1))
    return tasks


def _empty_filter(height: int, width: int) -> FilterResult:
    zeros = torch.zeros((height, width))
    return FilterResult(mask=torch.zeros((height, width), dtype=torch.bool), fused_depth=zeros,
                        c_geo=zeros, num_consistent=torch.zeros((height, width), dtype=torch.int32))


def view_filter_config(ctx: RunContext, scene, v: int, depth: torch.Tensor):
    """The filter config of view ``v``: with ``filter.dynamic_depth_steps``, its lambda from
    the view's hypothesis spacing at its median depth (``fusion.consistency``)."""
    from pipeline.inference import relative_depth_step

    cfg = ctx.config.filter
    median = median_valid_depth(depth) if cfg.dynamic_depth_steps is not None else None
    if median is None:
        return cfg
    step = relative_depth_step(scene, v, ctx.config.model, median)
    return dataclasses.replace(cfg, dynamic_lambda=depth_steps_lambda(cfg.dynamic_depth_steps,
                                                                      step))


def view_rel_step(ctx: RunContext, scene, v: int, depth: torch.Tensor) -> torch.Tensor | None:
    """(H, W) relative hypothesis step of view ``v`` at each pixel's depth (the adaptive
    check's input); None for the other checks."""
    from pipeline.inference import relative_depth_step

    if ctx.config.filter.check != "adaptive":
        return None
    return relative_depth_step(scene, v, ctx.config.model, depth.clamp_min(1e-6))


def filter_view(ctx: RunContext, store, scene, v: int) -> tuple[dict, list[int]]:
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
                              view_filter_config(ctx, scene, v, depth),
                              view_rel_step(ctx, scene, v, depth))
    else:
        result = _empty_filter(*depth.shape)
    # the kept points' positions only (no colours, normals or confidences): their ground bounds
    points = backproject(result.fused_depth, result.mask, view.K, view.cam_from_world)[0].numpy()
    frame = GroundFrame.from_dict(ctx.ground_frame)
    arrays = {"filtered_depth": result.fused_depth.numpy(), "mask": result.mask.numpy(),
              "c_geo": result.c_geo.numpy(),
              "num_consistent": result.num_consistent.clamp(0, 255).to(torch.uint8).numpy(),
              "ground_bounds": ground_bounds(frame, points), "num_points": np.int64(len(points))}
    return arrays, missing


def task(ctx: RunContext, views: tuple[int, ...], *after) -> TaskReport:
    """Consistency-filter ``views`` (arrays filtered_depth, mask, c_geo, num_consistent, ground
    bounds and point count); the done marker lists the neighbours that had no depth and holds
    the median depth of the kept pixels (None when none is kept)."""
    started, clock = time.time(), time.perf_counter()
    store, scene = ctx.store(), worker_scene(ctx)
    computed, skipped, failed, points, summaries = [], [], [], 0, []
    for v in views:
        if store.is_done("filter", v):
            skipped.append(v)
            continue
        try:
            arrays, missing = filter_view(ctx, store, scene, v)
            kept = arrays["filtered_depth"][arrays["mask"]]
            median = float(np.median(kept)) if len(kept) else None
            store.write_view("filter", v, info={
                "label": scene.views[v].name, "missing_neighbors": missing,
                "median_depth": median}, **arrays)
            computed.append(v)
            points += int(arrays["num_points"])
            summaries.append((v, *arrays["ground_bounds"].tolist(), int(arrays["num_points"]),
                              float("nan") if median is None else median))
        except Exception as exc:
            if is_disk_error(exc):
                raise
            log.warning("filter of view %s failed: %s", scene.views[v].name, exc)
            store.mark_failed("filter", v, exc, label=scene.views[v].name)
            failed.append(v)
    return task_report("filter", f"filter-{views[0]}", started, clock, computed=tuple(computed),
                       skipped=tuple(skipped), failed=tuple(failed), num_points=points,
                       filtered=tuple(summaries))


def verify(run: PlanContext) -> list[Task]:
    """Read back the filtered views' chunks."""
    return verify_views(run, "filter")


STAGE = Stage(
    name="filter", keyed_by="view", upstream=("infer",), plan=plan, task=task,
    verify=verify, config_sections=("filter", "ground"),
    config_fields={"scene": ("crs",)},
    arrays=(ArraySpec("filtered_depth", "filter", "float32", None, 0.0),
            ArraySpec("mask", "filter", "bool", None, False),
            ArraySpec("c_geo", "filter", "float32", None, 0.0),
            ArraySpec("num_consistent", "filter", "uint8", None, 0),
            ArraySpec("ground_bounds", "filter", "float64", (4,), float("nan")),  # u0 v0 u1 v1
            ArraySpec("num_points", "filter", "int64", (), 0)))
