"""How many views an infer or filter task takes when ``cluster.infer_views_per_task`` or
``cluster.filter_views_per_task`` is auto: enough for a task to last about
``cluster.task_target_s``, few enough for every task slot to get several tasks.

A Dask task costs the scheduler and the driver a few milliseconds of CPU each (about 6 and 5 ms
on a 2-core Zen 4 at 10,000 views, ``bench/scale_10k.py``); where they share the workers'
cores, that CPU is taken from the tasks. Views that take well under a second (small images, a
GPU) then spend a large share of the run on orchestration unless tasks hold many of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

VIEW_IO_S = 0.03
"""Seconds an infer task spends per view beyond the start-up estimate's compute (reading the
view's and its sources' images, writing its depth and probability chunks; 32x24 views on a
Zen 4 core: 0.044 s per view against an estimate of 0.011 s)."""
FILTER_VIEW_S = 0.05
"""Seconds the filter stage spends per view whatever its size (reading the view's and its
neighbours' chunks, writing its own)."""
FILTER_PIXEL_S = 7e-8
"""Seconds the filter stage spends per pixel and neighbour (768x576 views with 10 neighbours
took 0.36 s each on a Zen 4 core, 32x24 views with 4 neighbours 0.067 s)."""
TASKS_PER_SLOT = 4
"""Tasks per task slot at least (when there are views enough): a stage's tail, where slots
run out of tasks, then lasts at most about a quarter of a slot's share."""
MAX_VIEWS_PER_TASK = 64
"""Views per task at most: the work a killed task loses, and its done markers written at once."""
MIN_INFER_VIEWS = 2
"""An infer task reads its next view while it infers the current one."""
MIN_FILTER_VIEWS = 4


@dataclass(frozen=True)
class TaskSizes:
    """Views per infer task and per filter task, and why (for the log)."""

    infer: int
    filter: int
    reason: str


def views_per_task(view_s: float, minimum: int, num_views: int, slots: int,
                   target_s: float) -> int:
    """Views a task of ``view_s`` seconds per view takes: about ``target_s`` of work, at most
    ``num_views / (TASKS_PER_SLOT * slots)`` and ``MAX_VIEWS_PER_TASK``, at least ``minimum``."""
    by_time = math.ceil(target_s / max(view_s, 1e-6))
    by_balance = max(1, num_views // (TASKS_PER_SLOT * max(slots, 1)))
    return max(minimum, min(by_time, by_balance, MAX_VIEWS_PER_TASK))


def filter_view_seconds(width: int, height: int, neighbours: int) -> float:
    """About how long the filter stage takes per view of ``width`` x ``height`` px against
    ``neighbours`` neighbours, on one core."""
    return FILTER_VIEW_S + FILTER_PIXEL_S * width * height * max(neighbours, 1)


def task_sizes(infer: int | str, filter_: int | str, infer_view_s: float | None,
               width: int, height: int, neighbours: int, num_views: int, slots: int,
               target_s: float) -> TaskSizes:
    """``cluster.infer_views_per_task`` and ``filter_views_per_task`` resolved: an int stays,
    auto is sized by ``views_per_task`` from ``infer_view_s`` (the start-up estimate of one
    view's compute; None: no estimate, the minimum) and ``filter_view_seconds``."""
    notes = []
    if infer == "auto":
        if infer_view_s is None:
            infer = MIN_INFER_VIEWS
            notes.append("infer: no estimate of a view's time")
        else:
            seconds = infer_view_s + VIEW_IO_S
            infer = views_per_task(seconds, MIN_INFER_VIEWS, num_views, slots, target_s)
            notes.append(f"infer about {seconds:.2g} s a view")
    if filter_ == "auto":
        seconds = filter_view_seconds(width, height, neighbours)
        filter_ = views_per_task(seconds, MIN_FILTER_VIEWS, num_views, slots, target_s)
        notes.append(f"filter about {seconds:.2g} s a view")
    reason = (f"auto: tasks of about {target_s:g} s, at least {TASKS_PER_SLOT} per slot of "
              f"{slots}; " + ", ".join(notes)) if notes else "as configured"
    return TaskSizes(int(infer), int(filter_), reason)
