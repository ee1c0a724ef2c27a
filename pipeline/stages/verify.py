"""The ``verify`` of the stages keyed by view: on a resume, read back the chunks of the views
a stage has done; a view with a missing or damaged chunk loses its done marker (reported as
failed), so the plan that follows redoes it.

A task reads each of the stage's arrays for all its views at once (``RunStore.read_views``:
one round trip to zarr's I/O loop per array, not one per view and array) and only when that
read fails looks at its views one by one.
"""

from __future__ import annotations

import time

from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, batches, task_key
from pipeline.stages.worker import task_report
from pipeline.store import CorruptChunkError

MAX_VIEWS_PER_TASK = 256
"""At most this many views read back per verify task (one zarr read per array of the stage;
small enough that a resume of a few thousand views keeps every worker busy)."""
BYTES_PER_TASK = 64 << 20
"""And at most this many bytes of one (H, W) float32 array's views at once."""


def views_per_task(height: int, width: int) -> int:
    """Views per verify task for (H, W) views: ``BYTES_PER_TASK`` of float32, 1..256."""
    return max(1, min(MAX_VIEWS_PER_TASK, BYTES_PER_TASK // (4 * height * width)))


def _damaged(store, stage: str, views: tuple[int, ...]) -> tuple[int, ...]:
    """The views of ``views`` with a missing or damaged chunk of ``stage`` (their markers
    removed): one read per array, then per view only when one of them fails."""
    for spec in (a for a in store.registry.arrays if a.stage == stage):
        try:
            store.read_views(spec.name, views)
        except CorruptChunkError:
            return tuple(v for v in views if not store.is_done(stage, v, verify=True))
    return ()


def verify_task(ctx: RunContext, stage: str, views: tuple[int, ...], *after) -> TaskReport:
    """Read back the chunks of ``views`` marked done in ``stage``; damaged views lose their
    marker (reported as failed) and are redone by the plan that follows."""
    started, clock = time.time(), time.perf_counter()
    store = ctx.store()
    damaged = _damaged(store, stage, views)
    ok = tuple(v for v in views if v not in set(damaged))
    return task_report(f"verify_{stage}", f"verify-{stage}-{views[0]}", started, clock,
                       computed=ok, failed=damaged)


def verify_views(run: PlanContext, stage: str) -> list[Task]:
    """Tasks reading back the chunks of the views ``stage`` has done (``views_per_task``)."""
    _, height, width = run.store.shape
    return [Task(task_key(f"verify_{stage}", b[0], run.token), f"verify_{stage}", b,
                 verify_task, (run.ctx, stage, b))
            for b in batches(run.store.done_keys(stage), views_per_task(height, width))]
