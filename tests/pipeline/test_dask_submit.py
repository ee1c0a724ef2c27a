"""Submitting a run's tasks to a real Dask cluster (``pipeline.runner.execute.run_on_dask``):
one graph per run of tasks that need the same resources, dependencies delivered as the
reports of the tasks they wait for, priorities and resources honoured."""

from __future__ import annotations

import threading
import time

import pytest

from pipeline.runner.execute import run_on_dask
from pipeline.stages.records import Task, TaskReport

_ORDER: list[str] = []
_LOCK = threading.Lock()


def _step(name: str, *after: TaskReport) -> TaskReport:
    """A task that records when it ran and which reports it was given."""
    time.sleep(0.02)
    with _LOCK:
        _ORDER.append(name)
    return TaskReport(stage="s", key=name, computed=(name,),
                      skipped=tuple(r.key for r in after))


@pytest.fixture
def cluster():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=":0", resources={"GPU": 1}) as local, \
            Client(local) as client:
        _ORDER.clear()
        yield local, client


def _graphs_sent(local) -> int:
    return sum(1 for _, event in local.scheduler.get_events("scheduler")
               if isinstance(event, dict) and event.get("action") == "update-graph")


def test_tasks_go_as_one_graph_per_resource_run_with_their_dependencies(cluster):
    local, client = cluster
    gpu = {"GPU": 1}
    tasks = [Task(f"infer-{i}", "infer", (i,), _step, (f"infer-{i}",), resources=gpu)
             for i in range(40)]
    tasks += [Task(f"filter-{i}", "filter", (i,), _step, (f"filter-{i}",),
                   deps=(f"infer-{i}", f"infer-{(i + 1) % 40}", "done-before"), priority=1)
              for i in range(40)]
    before = _graphs_sent(local)
    outcomes = run_on_dask(client, tasks)
    assert _graphs_sent(local) - before == 2           # the GPU run, then the rest
    by_key = {o.task.key: o for o in outcomes}
    assert sorted(by_key) == sorted(t.key for t in tasks)
    assert all(o.error is None for o in outcomes)
    for i in range(40):   # a filter task got its views' infer reports, nothing for a done one
        assert by_key[f"filter-{i}"].report.skipped == (f"infer-{i}", f"infer-{(i + 1) % 40}")
        assert _ORDER.index(f"filter-{i}") > _ORDER.index(f"infer-{(i + 1) % 40}")


def test_ready_tasks_run_in_priority_order(cluster):
    _, client = cluster
    priorities = [3, 50, 7, 20, 1, 9]
    tasks = [Task(f"fuse-{i}", "fuse", (i,), _step, (f"fuse-{i}",), priority=p)
             for i, p in enumerate(priorities)]
    run_on_dask(client, tasks)
    assert _ORDER == [f"fuse-{i}" for i in sorted(range(6), key=lambda i: -priorities[i])]
