"""Auto-sized infer and filter tasks (``cluster.*_views_per_task: auto``): quick views are
batched into tasks of about ``cluster.task_target_s``, slow ones stay at the minimum, and no
stage gets fewer than 4 tasks per slot while it has views for them."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import load_run_config
from pipeline.runner.driver import PreparedRun, sized_tasks
from pipeline.scene import Scene, View
from pipeline.stages import filter as view_filter
from pipeline.stages import infer
from pipeline.stages.records import PlanContext, RunContext
from pipeline.stages.registry import REGISTRY
from pipeline.store import RunStore
from pipeline.task_sizing import (MAX_VIEWS_PER_TASK, MIN_FILTER_VIEWS, MIN_INFER_VIEWS,
                                  VIEW_IO_S, filter_view_seconds, task_sizes, views_per_task)


def test_a_task_holds_about_the_target_seconds_of_views():
    assert views_per_task(0.1, 2, 10_000, 2, 2.0) == 20
    assert views_per_task(0.3, 2, 10_000, 2, 2.0) == 7          # 2.1 s: the target reached
    assert views_per_task(90.0, 2, 10_000, 2, 2.0) == 2         # slow views: the minimum
    assert views_per_task(1e-4, 2, 10_000, 2, 2.0) == MAX_VIEWS_PER_TASK


def test_every_slot_gets_four_tasks_while_there_are_views_for_them():
    assert views_per_task(0.01, 2, 400, 2, 2.0) == 50           # 400 views, 8 tasks
    assert views_per_task(0.01, 2, 400, 100, 2.0) == 2          # a big cluster: the minimum
    assert views_per_task(0.01, 4, 8, 2, 2.0) == 4


def test_set_sizes_stay_and_auto_ones_follow_the_estimate():
    kept = task_sizes(3, 5, 0.001, 32, 24, 4, 10_000, 2, 2.0)
    assert (kept.infer, kept.filter, kept.reason) == (3, 5, "as configured")
    quick = task_sizes("auto", "auto", 0.02, 32, 24, 4, 10_000, 2, 2.0)
    assert quick.infer == int(np.ceil(2.0 / (0.02 + VIEW_IO_S)))
    assert quick.filter == int(np.ceil(2.0 / filter_view_seconds(32, 24, 4)))
    assert "infer about 0.05 s a view" in quick.reason and "4 per slot of 2" in quick.reason
    slow = task_sizes("auto", "auto", 95.0, 768, 576, 10, 40, 2, 2.0)
    assert slow.infer == MIN_INFER_VIEWS
    assert slow.filter == 40 // (4 * 2)     # 0.36 s a view: 6 for 2 s, but 4 tasks a slot
    big = task_sizes("auto", "auto", 95.0, 3000, 2000, 10, 400, 2, 2.0)
    assert big.filter == MIN_FILTER_VIEWS
    blind = task_sizes("auto", 4, None, 32, 24, 4, 10_000, 2, 2.0)
    assert blind.infer == MIN_INFER_VIEWS and "no estimate" in blind.reason


@pytest.mark.parametrize("value", [0, -2, "some", 1.5])
def test_a_bad_views_per_task_is_refused(value):
    with pytest.raises(ValueError, match=r"cluster\.infer_views_per_task.*(auto|integer)"):
        load_run_config(None, [f"cluster.infer_views_per_task={value}"])


def test_a_run_of_quick_views_plans_big_tasks(tmp_path):
    """What the driver does once connected: the plans of a 600-view run of 32x24 views
    estimated at 10 ms each take tens of views a task, each view exactly once."""
    views = [View(f"{i:08d}", f"/x/{i}.jpg", 32, 24, np.eye(3), np.eye(4),
                  neighbors=tuple((j, 1.0) for j in (i - 1, i + 1) if 0 <= j < 600))
             for i in range(600)]
    scene = Scene("/x", "mvsnet", tuple(views))
    config = load_run_config(None, ["filter.num_neighbors=2"])
    out = tmp_path / "out"
    ctx = RunContext(str(out), "/x", str(out / "work"), "s", "c", {}, {}, config, REGISTRY)
    store = RunStore.create_or_open(out, REGISTRY, 600, 24, 32,
                                    {n: "x" for n in REGISTRY.fingerprint_names}, {})
    run = sized_tasks(PreparedRun(store, scene, ctx, False, view_seconds=0.01), threads=2)
    sizes = run.ctx.config.cluster
    assert sizes.infer_views_per_task == int(np.ceil(2.0 / (0.01 + VIEW_IO_S)))   # 50
    assert sizes.filter_views_per_task == int(np.ceil(2.0 / filter_view_seconds(32, 24, 2)))
    plan = PlanContext(store, scene, run.ctx, token="tok")
    plan.batch = infer.plan(plan)
    filters = view_filter.plan(plan)
    assert len(plan.batch) == 12 and len(filters) == -(-600 // sizes.filter_views_per_task)
    for tasks in (plan.batch, filters):
        assert sorted(v for t in tasks for v in t.items) == list(range(600))
