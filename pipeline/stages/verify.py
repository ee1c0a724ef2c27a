"""The ``verify`` of the stages keyed by view: on a resume, check the chunks of the views a
stage has done; a view with a missing or damaged chunk loses its done marker (reported as
failed), so the plan that follows redoes it.

Two checks (``cluster.verify_read_back``):

- every done view, by listing (``check_by_listing``): one listing of the stage's markers and
  the size of each of its chunks (a ``stat`` each in a local folder, one listing per array
  on object storage); a view whose chunk is missing or empty is forgotten at once.
- read back and checksummed (crc32c), in tasks: under ``recent`` only the views marked done
  within ``cluster.verify_recent_s`` of the run's last marker (any stage's), under ``all``
  every one.

Why ``recent`` suffices against interruptions: chunks and markers are renamed (or uploaded)
into place whole, and a marker only after its chunks, so a killed process or worker leaves
no marker over a partial chunk. What a machine crash (power, kernel) can lose is what the
operating system had not yet written back: files renamed in the last seconds or minutes before
it, left empty or partly written. Those lie within the window before the last marker, since
nothing marked was written after it; ``verify_recent_s: auto`` takes that window from the host
(``pipeline.writeback``: none where it has not restarted since, the kernel's writeback delay
where it has). A chunk damaged later (a bad disk, a stray edit) is only caught by ``all``.

A read-back task checks each chunk's crc32c checksum on its bytes (``RunStore.chunk_intact``),
which is what reading it checks, without decompressing it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, batches, task_key
from pipeline.stages.worker import task_report
from pipeline.writeback import lost_write_window

log = logging.getLogger("d2hc.run")

MAX_VIEWS_PER_TASK = 256
"""At most this many views read back per verify task (small enough that a resume of a few
thousand views keeps every worker busy)."""
BYTES_PER_TASK = 64 << 20
"""And at most this many bytes of one (H, W) float32 array's views at once."""
READ_BACK_HERE_BYTES = 256 << 20
"""A resume whose read-back holds at most this many bytes (what ``verify_read_back: recent``
finds: the views of a run's last seconds) reads them in the driver, not waiting for fresh
workers to start and import the stages (on a 1,000-view resume that wait was most of the
check's 15.7 s); more go to the cluster."""


def read_back_here(tasks: list[Task], store) -> bool:
    """Whether the read-back ``tasks`` are small enough for the driver
    (``READ_BACK_HERE_BYTES``, counting every array of a view as float32)."""
    _, height, width = store.shape
    arrays = {}
    for spec in store.registry.arrays:
        arrays[f"verify_{spec.stage}"] = arrays.get(f"verify_{spec.stage}", 0) + 1
    total = sum(len(t.items) * arrays.get(t.stage, 1) * 4 * height * width for t in tasks)
    return total <= READ_BACK_HERE_BYTES


def views_per_task(height: int, width: int) -> int:
    """Views per verify task for (H, W) views: ``BYTES_PER_TASK`` of float32, 1..256."""
    return max(1, min(MAX_VIEWS_PER_TASK, BYTES_PER_TASK // (4 * height * width)))


def _damaged(store, stage: str, views: tuple[int, ...]) -> tuple[int, ...]:
    """The views of ``views`` with a missing or damaged chunk of ``stage``, their markers
    removed: each chunk's crc32c checked (``RunStore.chunk_intact``; what a read checks,
    without decompressing)."""
    damaged = tuple(v for v in views if store.damaged_arrays(stage, v))
    for v in damaged:
        store.forget(stage, v)
    return damaged


def verify_task(ctx: RunContext, stage: str, views: tuple[int, ...], *after) -> TaskReport:
    """Read back the chunks of ``views`` marked done in ``stage``; damaged views lose their
    marker (reported as failed) and are redone by the plan that follows."""
    started, clock = time.time(), time.perf_counter()
    store = ctx.store()
    damaged = _damaged(store, stage, views)
    ok = tuple(v for v in views if v not in set(damaged))
    return task_report(f"verify_{stage}", f"verify-{stage}-{views[0]}", started, clock,
                       computed=ok, failed=damaged)


def check_by_listing(store, stage: str, read_back: str = "recent",
                     recent_s: float | str = "auto",
                     done_times: Callable[[str], dict] | None = None
                     ) -> tuple[list[int], list[int], str]:
    """(views to read back, views lost, what was read back and why) of the views ``stage`` has
    marked done, from listings only (the module docstring says why). Lost views (a chunk
    missing or empty) are forgotten here; the others are read back when ``read_back`` is all,
    or when their marker is within ``recent_s`` of the run's newest one (any stage's), or has
    no time; ``recent_s`` auto: ``pipeline.writeback.lost_write_window``. ``done_times(stage)``
    lists a stage's markers (default ``store.done_times``; the driver's lists each stage once
    for all the view stages it checks); the other stages' are listed only under recent."""
    done_times = done_times or store.done_times
    times = done_times(stage)
    views = sorted(times)
    if not views:
        return [], [], "nothing marked done"
    ok = np.ones(len(views), dtype=bool)
    for spec in (a for a in store.registry.arrays if a.stage == stage):
        ok &= store.chunk_sizes(spec.name, views) > 0
    lost = [v for v, good in zip(views, ok) if not good]
    for v in lost:
        store.forget(stage, v)
    kept = [v for v, good in zip(views, ok) if good]
    if read_back == "all":
        return kept, lost, "all"
    marked = [times] + [done_times(name) for name in store.registry.names if name != stage]
    last = max((t for ts in marked for t in ts.values() if t is not None), default=None)
    if recent_s == "auto":
        window = lost_write_window(store.location, last)
        recent_s, why = window.seconds, window.reason
    else:
        why = "cluster.verify_recent_s"
    since = None if last is None else last - recent_s
    recent = [v for v in kept if since is None or times[v] is None or times[v] >= since]
    return recent, lost, f"marked done within {recent_s:g} s of the last one: {why}"


def verify_views(run: PlanContext, stage: str) -> list[Task]:
    """On a resume, ``check_by_listing`` (views lost are forgotten and logged), then tasks
    reading back the chunks of the views it names (``views_per_task`` a task)."""
    cluster = run.ctx.config.cluster
    views, lost, why = check_by_listing(run.store, stage, cluster.verify_read_back,
                                        cluster.verify_recent_s, run.done_times)
    if lost:
        log.warning("%s: %d views marked done have a missing or empty chunk and are redone: %s",
                    stage, len(lost), lost[:20])
    log.info("%s: %d views read back (%s)", stage, len(views), why)
    _, height, width = run.store.shape
    return [Task(task_key(f"verify_{stage}", b[0], run.token), f"verify_{stage}", b,
                 verify_task, (run.ctx, stage, b))
            for b in batches(views, views_per_task(height, width))]
