"""``d2hc status``'s rate and remaining time: task slots over the mean task seconds per key of
this run's finished tasks (``OUT/tasks.jsonl``), not the spread of the done markers' times."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest

from configs.loader import to_dict
from pipeline.run_folder import TASK_LOG_FILE
from pipeline.run_status import format_status, run_status
from pipeline.store import RunStore
from pipeline.stages.registry import REGISTRY
from run_helpers import run_config

NUM_VIEWS = 40
SCHEDULER = "scheduler: tcp://127.0.0.1:8786, 2 workers, 2 threads; no dashboard"


def _running_folder(out, done, tasks, slots=(("workers", 2), ("threads", 2), ("gpu_workers", 0)),
                    scheduler=SCHEDULER, config_overrides=()):
    """A run folder of 40 views whose driver (this process) is running: ``done`` maps a stage
    to its done views, ``tasks`` lists this run's finished tasks as (stage, views, seconds,
    worker); one task of an earlier run (100 s a view) is in tasks.jsonl too."""
    started = time.time() - 60
    store = RunStore.create_or_open(out, REGISTRY, NUM_VIEWS, 8, 8,
                                    {n: "x" for n in REGISTRY.fingerprint_names},
                                    to_dict(run_config(*config_overrides)))
    for stage, views in done.items():
        for v in views:
            store.mark_done(stage, v)   # written within milliseconds of each other
    state = {"state": "running", "pid": os.getpid(), "host": socket.gethostname(),
             "started_unix": started, "scheduler": scheduler, **dict(slots)}
    (out / "run.json").write_text(json.dumps(state))
    earlier = {"stage": "infer", "key": "infer-old", "computed": [0], "seconds": 100.0,
               "worker": "old:1", "run_started_unix": started - 3600}
    lines = [earlier] + [{"stage": stage, "key": f"{stage}-{views[0]}", "computed": list(views),
                          "skipped": [], "failed": [], "seconds": seconds, "started": started,
                          "worker": worker, "run_started_unix": started + 1.0}
                         for stage, views, seconds, worker in tasks]
    (out / TASK_LOG_FILE).write_text("".join(json.dumps(line) + "\n" for line in lines))
    return out


def _stage(status, name):
    return next(s for s in status.stages if s.stage == name)


def test_two_workers_finishing_together_give_the_rate_of_their_task_times(tmp_path):
    out = _running_folder(tmp_path / "out", {"infer": [0, 1]},
                          [("infer", (0,), 10.0, "h:1"), ("infer", (1,), 10.0, "h:2")])
    status = run_status(out, REGISTRY)
    infer = _stage(status, "infer")
    assert infer.rate_per_s == pytest.approx(0.2)        # 2 slots / 10 s per view
    assert infer.eta_s == pytest.approx(190.0)           # 38 views left
    assert status.eta_s == pytest.approx(190.0)
    assert status.eta_unknown == ("filter", "tile", "fuse", "merge", "dsm", "ortho", "report")
    text = format_status(status)
    assert "estimated remaining 3m10s plus filter, tile" in text
    assert any(line.split() == ["infer", "2/40", "0", "0.20", "3m10s"]
               for line in text.splitlines())


def test_tasks_of_several_views_count_seconds_per_view(tmp_path):
    out = _running_folder(tmp_path / "out", {"infer": [0, 1, 2, 3]},
                          [("infer", (0, 1), 20.0, "h:1"), ("infer", (2, 3), 20.0, "h:2")])
    assert _stage(run_status(out, REGISTRY), "infer").eta_s == pytest.approx(36 * 10.0 / 2)


def test_infer_and_filter_share_the_slots(tmp_path):
    out = _running_folder(tmp_path / "out", {"infer": [0, 1, 2, 3], "filter": [0, 1]},
                          [("infer", (0, 1), 20.0, "h:1"), ("infer", (2, 3), 20.0, "h:2"),
                           ("filter", (0, 1), 4.0, "h:1")])
    status = run_status(out, REGISTRY)
    assert _stage(status, "infer").eta_s == pytest.approx(180.0)
    assert _stage(status, "filter").eta_s == pytest.approx(38 * 2.0 / 2)
    assert status.eta_s == pytest.approx(180.0 + 38.0)


def test_slots_come_from_the_scheduler_line_or_the_workers_seen(tmp_path):
    tasks = [("infer", (0,), 10.0, "h:1"), ("infer", (1,), 10.0, "h:2")]
    three = _running_folder(tmp_path / "a", {"infer": [0, 1]}, tasks, slots=(),
                            scheduler=SCHEDULER.replace("2 workers, 2 threads",
                                                        "3 workers, 3 threads"))
    assert _stage(run_status(three, REGISTRY), "infer").eta_s == pytest.approx(38 * 10.0 / 3)
    seen = _running_folder(tmp_path / "b", {"infer": [0, 1]}, tasks, slots=(), scheduler=None)
    assert _stage(run_status(seen, REGISTRY), "infer").eta_s == pytest.approx(38 * 10.0 / 2)
    adaptive = _running_folder(tmp_path / "d", {"infer": [0, 1]}, tasks,   # started at 0 workers
                               slots=(("workers", 0), ("threads", 0)),
                               scheduler=SCHEDULER.replace("2 workers, 2 threads",
                                                           "0 workers, 0 threads"))
    assert _stage(run_status(adaptive, REGISTRY), "infer").eta_s == pytest.approx(38 * 10.0 / 2)
    alone = _running_folder(tmp_path / "c", {"infer": [0, 1]}, tasks, slots=(),
                            scheduler="scheduler: synchronous (every task in this process)")
    assert _stage(run_status(alone, REGISTRY), "infer").eta_s == pytest.approx(38 * 10.0)


def test_infer_on_gpu_workers_has_their_slots(tmp_path):
    out = _running_folder(tmp_path / "out", {"infer": [0, 1]},
                          [("infer", (0,), 10.0, "gpu:1"), ("infer", (1,), 10.0, "gpu:1")],
                          slots=(("workers", 5), ("threads", 5), ("gpu_workers", 1)),
                          config_overrides=("cluster.use_gpu=true",))
    assert _stage(run_status(out, REGISTRY), "infer").eta_s == pytest.approx(380.0)


def test_a_stage_without_finished_tasks_in_this_run_is_not_estimated(tmp_path):
    out = _running_folder(tmp_path / "out", {"infer": [0]}, [])   # only the earlier run's task
    status = run_status(out, REGISTRY)
    assert _stage(status, "infer").rate_per_s is None and _stage(status, "infer").eta_s is None
    assert "infer" in status.eta_unknown


def test_a_real_run_records_its_slots_and_status_reads_its_tasks(reference_run):
    out, _ = reference_run
    state = json.loads((out / "run.json").read_text())
    assert (state["workers"], state["threads"], state["gpu_workers"]) == (2, 2, 0)
    lines = [json.loads(line) for line in (out / TASK_LOG_FILE).read_text().splitlines()]
    infer = [line for line in lines if line["stage"] == "infer" and line["computed"]
             and line["run_started_unix"] >= state["started_unix"]]
    per_view = sum(line["seconds"] for line in infer) / sum(len(line["computed"]) for line in infer)
    status = run_status(out, REGISTRY)
    assert _stage(status, "infer").rate_per_s == pytest.approx(2 / per_view)
    assert all(s.eta_s == 0.0 for s in status.stages)   # complete


SEEN: list = []


def _first(*_):
    from pipeline.stages.records import TaskReport
    return TaskReport(stage="infer", key="a", seconds=1.0, computed=(0,))


def _second(*_):
    """Waits (up to 20 s) for the driver to log the first task, and fails if it never does."""
    from pipeline.stages.records import TaskReport
    deadline = time.time() + 20
    while "a" not in SEEN and time.time() < deadline:
        time.sleep(0.01)
    if "a" not in SEEN:
        raise RuntimeError("the first task was not logged while the second ran")
    return TaskReport(stage="infer", key="b", seconds=1.0, computed=(1,))


@pytest.mark.parametrize("where", ["in process", "dask"])
def test_each_task_is_logged_as_it_finishes_not_when_the_phase_ends(where):
    """``d2hc status`` reads ``OUT/tasks.jsonl`` while a phase runs (a 40-view infer phase at
    768 px takes most of an hour): each task reaches the driver's log before the next ends."""
    from pipeline.runner.execute import Progress, run_in_process, run_on_dask
    from pipeline.stages.records import Task

    SEEN.clear()
    tasks = [Task("a", "infer", (0,), _first, ()), Task("b", "infer", (1,), _second, (), ("a",))]
    progress = Progress({"infer": (0, 2)}, enabled=False,
                        on_finished=lambda outcome: SEEN.append(outcome.task.key))
    if where == "in process":
        outcomes = run_in_process(tasks, progress)
    else:
        from distributed import Client

        with Client(processes=False, n_workers=1, threads_per_worker=1,
                    dashboard_address=None) as client:
            outcomes = run_on_dask(client, tasks, progress)
    assert [o.error for o in outcomes] == [None, None]
    assert SEEN == ["a", "b"]
