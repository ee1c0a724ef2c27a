"""The infer stage: depth and probability of each view (``DepthInferencer``), one task per
batch of ``cluster.infer_views_per_task`` views.

Keys: view indices. Outputs: the store's (V, H, W) float32 arrays ``depth`` (camera z,
metres; 0 = none) and ``prob``. Fingerprints: the scene, the checkpoint and ``config/infer``
(scene and model, less what says how it runs). Infer tasks ask for the resource GPU=1 when
``cluster.use_gpu``. On a resume its views' chunks are read back (``verify_views``).
"""

from __future__ import annotations

import logging
import time

from pipeline.disk import is_disk_error
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, batches, task_key
from pipeline.stages.spec import ArraySpec, Stage
from pipeline.stages.verify import verify_views
from pipeline.stages.worker import task_report, worker_estimator, worker_scene

log = logging.getLogger("pipeline.stages")


def pending(run: PlanContext, name: str) -> list[int]:
    """The views stage ``name`` (keyed by view) has not done."""
    return sorted(set(range(len(run.scene))) - set(run.store.done_keys(name)))


def plan(run: PlanContext) -> list[Task]:
    """Infer tasks for the views not inferred yet."""
    cfg = run.ctx.config
    resources = {"GPU": 1} if cfg.cluster.use_gpu else None
    return [Task(task_key("infer", b[0], run.token), "infer", b, task, (run.ctx, b),
                 resources=resources)
            for b in batches(pending(run, "infer"), cfg.cluster.infer_views_per_task)]


def task(ctx: RunContext, views: tuple[int, ...], *after) -> TaskReport:
    """Depth and probability of ``views`` into the store (arrays ``depth``, ``prob``)."""
    started, clock = time.time(), time.perf_counter()
    store, scene = ctx.store(), worker_scene(ctx)
    computed, failed = [], []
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


def verify(run: PlanContext) -> list[Task]:
    """Read back the depth and probability chunks of the inferred views."""
    return verify_views(run, "infer")


STAGE = Stage(
    name="infer", keyed_by="view", upstream=(), plan=plan, task=task,
    verify=verify, inputs=("scene", "checkpoint"),
    config_sections=("scene", "model"),
    # how it runs, not what it computes (the checkpoint's bytes have their own fingerprint;
    # precision and compilation move depth only within the fast path's tested bounds); the
    # CRS belongs to the filter's fingerprint (the ground frame)
    config_skipped={"model": ("checkpoint", "narrow_checkpoint", "device", "torch_threads",
                              "precision", "compile"),
                    "scene": ("crs",)},
    arrays=(ArraySpec("depth", "infer", "float32", None, 0.0),
            ArraySpec("prob", "infer", "float32", None, 0.0)))
