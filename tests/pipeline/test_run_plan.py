"""Planning and in-process execution of ``d2hc run``'s tasks (no cluster): dependencies,
resources, and what happens to the tasks that wait for a failed one."""

from __future__ import annotations

import numpy as np

from pipeline.config import load_run_config
from pipeline.runner.execute import DependencyFailed, run_in_process
from pipeline.scene import Scene, View
from pipeline.stages import filter as view_filter
from pipeline.stages import infer
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport
from pipeline.stages.registry import REGISTRY
from pipeline.store import RunStore


def test_plan_filter_waits_for_its_views_and_neighbours_infer_only(tmp_path):
    neighbours = {0: (1,), 1: (0, 2), 2: (1,), 3: (4,), 4: (3,), 5: (4,)}
    views = [View(f"{i:08d}", f"/x/{i}.jpg", 8, 8, np.eye(3), np.eye(4),
                  neighbors=tuple((j, 1.0) for j in neighbours[i])) for i in range(6)]
    scene = Scene("/x", "mvsnet", tuple(views))
    config = load_run_config(None, ["cluster.infer_views_per_task=2",
                                    "cluster.filter_views_per_task=2", "cluster.use_gpu=true"])
    out = tmp_path / "out"
    ctx = RunContext(str(out), "/x", str(out / "work"), "s", "c", {}, {}, config, REGISTRY)
    store = RunStore.create_or_open(out, REGISTRY, 6, 8, 8,
                                    {n: "x" for n in REGISTRY.fingerprint_names}, {})
    for v in (0, 1):   # inferred by an earlier run: no task, no dependency
        store.mark_done("infer", v)
    run = PlanContext(store, scene, ctx, token="tok")
    run.batch = infer.plan(run)
    tasks = run.batch + view_filter.plan(run)
    by_key = {t.key: t for t in tasks}
    assert [t.key for t in tasks] == ["infer-000002-tok", "infer-000004-tok", "filter-000000-tok",
                                      "filter-000002-tok", "filter-000004-tok"]
    assert by_key["infer-000002-tok"].items == (2, 3)
    assert all(t.resources == {"GPU": 1} for t in tasks if t.stage == "infer")
    assert all(t.resources is None for t in tasks if t.stage == "filter")
    assert by_key["filter-000000-tok"].deps == ("infer-000002-tok",)         # view 2 via 1
    assert by_key["filter-000002-tok"].deps == ("infer-000002-tok", "infer-000004-tok")
    assert by_key["filter-000004-tok"].deps == ("infer-000002-tok", "infer-000004-tok")  # 3


def _ok(name, *after):
    return TaskReport(stage="s", key=name, computed=(name,))


def _fail(name, *after):
    raise OSError(f"{name} cannot be written")


def test_in_process_execution_skips_the_dependants_of_a_failed_task():
    tasks = [Task("a", "s", ("a",), _ok, ("a",)), Task("b", "s", ("b",), _fail, ("b",)),
             Task("c", "s", ("c",), _ok, ("c",), deps=("a",)),
             Task("d", "s", ("d",), _ok, ("d",), deps=("a", "b"))]
    outcomes = {o.task.key: o for o in run_in_process(tasks)}
    assert outcomes["a"].report.computed == ("a",) and outcomes["c"].report.computed == ("c",)
    assert isinstance(outcomes["b"].error, OSError)
    assert isinstance(outcomes["d"].error, DependencyFailed)
    assert "b failed (b cannot be written)" in str(outcomes["d"].error)


def _child_peak_mb(queue) -> None:
    from pipeline.stages.worker import peak_rss_mb

    queue.put(peak_rss_mb())


def test_task_peak_memory_is_the_workers_own_not_its_spawning_parents():
    """Worker processes are spawned by the driver; a large driver must not inflate their
    reported peak (ru_maxrss survives execve, VmHWM does not)."""
    import multiprocessing

    ballast = np.ones(600 << 17)          # 600 MiB touched in this (the parent) process
    ballast[::4096] = 2.0
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_child_peak_mb, args=(queue,))
    child.start()
    child_peak = queue.get(timeout=120)
    child.join()
    del ballast
    assert 10 < child_peak < 450, child_peak   # the child's interpreter + numpy + torch imports


def test_fuse_tasks_run_largest_first(tmp_path):
    """Fuse tasks of unequal size: the scheduler is told to start the largest (by the points of
    the views their tiles read) first, so the stage does not end with one slot busy on a large
    task while the others wait; every tile is still planned exactly once."""
    from pipeline.run_folder import TileEntry, TilePlan, write_tile_plan
    from pipeline.stages import fuse
    from tiling import GroundFrame, TileGrid

    out = tmp_path / "out"
    config = load_run_config(None, ["cluster.fuse_tiles_per_task=2"])
    ctx = RunContext(str(out), "/x", str(out / "work"), "s", "c", {}, {}, config, REGISTRY)
    store = RunStore.create_or_open(out, REGISTRY, 6, 8, 8,
                                    {n: "x" for n in REGISTRY.fingerprint_names}, {})
    grid = TileGrid.covering(GroundFrame(np.eye(3), np.zeros(3)), np.array([0, 0, 50, 10.0]),
                             10.0, 0.0)
    points = [10, 50, 30, 50, 5]       # tasks: (t0, t1) 60, (t2, t3) 80, (t4) 5
    tiles = tuple(TileEntry(i, f"t_000_{i:03d}", (i,), p) for i, p in enumerate(points))
    write_tile_plan(out, TilePlan(grid, tiles, tuple(range(5)), sum(points)))
    store.mark_done("tile", "run")
    tasks = fuse.plan(PlanContext(store, Scene("/x", "mvsnet", ()), ctx, token="tok"))
    assert sorted(item for t in tasks for item in t.items) == sorted(t.id for t in tiles)
    by_priority = sorted(tasks, key=lambda t: -t.priority)
    assert [t.items for t in by_priority] == [("t_000_002", "t_000_003"),
                                               ("t_000_000", "t_000_001"), ("t_000_004",)]
