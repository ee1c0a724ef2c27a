"""Executing a task list: in this process one task after another, or on a Dask cluster.

Both executors take tasks in dependency order (each stage's ``plan``, ``pipeline.stages``) and
return one ``Outcome`` per task: its ``TaskReport`` or the error that stopped it. A task whose
dependency failed is not run (in-process) or fails with that dependency's error (Dask); either
way its outcome carries an error, and the driver records it against the task's keys. Progress is shown
per stage as tqdm bars advanced as tasks complete (``as_completed``).
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pipeline.stages.records import Task, TaskReport

log = logging.getLogger(__name__)


class DependencyFailed(RuntimeError):
    """A task was not run because a task it waits for failed."""


class SchedulerLost(RuntimeError):
    """The Dask scheduler went away mid-run (its futures came back cancelled). Not a failure of
    any view: nothing is recorded against the keys, and the run resumes where it stopped."""

    exit_status = 1


class Terminated(KeyboardInterrupt):
    """The driver got SIGTERM (a batch scheduler's or a user's ``kill``): the run stops as on
    Ctrl-C, closing its cluster and leaving ``OUT/run.json`` stopped and resumable."""

    def __init__(self, signum: int):
        import signal

        self.signum = signum
        super().__init__(f"terminated by {signal.Signals(signum).name}")


@dataclass(frozen=True)
class Outcome:
    """What became of one task; ``finished`` is the driver's clock (epoch seconds)."""

    task: Task
    report: TaskReport | None
    error: BaseException | None
    finished: float


class Progress:
    """One tqdm bar per stage: ``totals`` stage -> (keys already done, keys in all); and
    ``on_finished(outcome)``, when given, called for each task as it finishes (the driver's
    task log, which ``d2hc status`` reads while the phase runs)."""

    def __init__(self, totals: dict[str, tuple[int, int]], enabled: bool,
                 on_finished: Callable[[Outcome], None] | None = None):
        self.on_finished = on_finished
        self.bars = {}
        if enabled:
            from tqdm import tqdm

            for position, (stage, (done, total)) in enumerate(totals.items()):
                self.bars[stage] = tqdm(total=total, initial=done, desc=f"{stage:<6}",
                                        unit="key", position=position, leave=True,
                                        dynamic_ncols=True)

    def finished(self, outcome: Outcome) -> None:
        stage = outcome.task.stage
        if stage in self.bars:
            self.bars[stage].update(len(outcome.task.items))
        if self.on_finished is not None:
            self.on_finished(outcome)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


def _stage_totals(tasks: Sequence[Task]) -> dict[str, tuple[int, int]]:
    totals: dict[str, tuple[int, int]] = {}
    for task in tasks:
        done, total = totals.get(task.stage, (0, 0))
        totals[task.stage] = (done, total + len(task.items))
    return totals


def run_in_process(tasks: Sequence[Task], progress: Progress | None = None) -> list[Outcome]:
    """Run ``tasks`` here, in order; a task whose dependency failed is skipped with an error."""
    progress = progress or Progress(_stage_totals(tasks), enabled=False)
    outcomes: dict[str, Outcome] = {}
    for task in tasks:
        deps = [outcomes[d] for d in task.deps if d in outcomes]
        failed = [d for d in deps if d.error is not None]
        if failed:
            error = DependencyFailed(f"not run: {failed[0].task.key} failed ({failed[0].error})")
            outcomes[task.key] = Outcome(task, None, error, time.time())
        else:
            try:
                report = task.func(*task.args, *[d.report for d in deps])
                outcomes[task.key] = Outcome(task, report, None, time.time())
            except Exception as exc:
                log.debug("task %s failed", task.key, exc_info=True)
                outcomes[task.key] = Outcome(task, None, exc, time.time())
        progress.finished(outcomes[task.key])
    return list(outcomes.values())


def _submit(client, tasks: Sequence[Task], retries: int) -> dict:
    """{task key: future} of ``tasks`` (in dependency order), sent to the scheduler as one
    graph per run of consecutive tasks that need the same resources, not one graph per task:
    a scheduler takes milliseconds over each graph it is sent, and at 10,000 views the first
    task waited 2 s for 500 single-task graphs. Within a graph a dependency is a reference to
    its key, across graphs its future; the ones outside ``tasks`` are done already. Each
    task's ``priority`` travels as a per-key annotation, its function and arguments as bytes
    (``pipeline.task_payload``) that only the workers unpickle."""
    from dask._task_spec import Task as GraphTask
    from dask._task_spec import TaskRef

    from pipeline.task_payload import packed, run_packed

    keys = {t.key for t in tasks}
    futures: dict = {}
    for _, same in itertools.groupby(tasks, key=lambda t: t.resources):
        run = list(same)
        graph = {}
        for task in run:
            deps = [futures[d] if d in futures else TaskRef(d) for d in task.deps if d in keys]
            graph[task.key] = GraphTask(task.key, run_packed, packed(task.func, task.args),
                                        *deps)
        priority = {t.key: t.priority for t in run}
        submitted = client.get(graph, list(graph), sync=False, resources=run[0].resources,
                               retries=retries,
                               priority=priority.__getitem__ if any(priority.values()) else 0)
        futures.update(zip(graph, submitted))
    return futures


def run_on_dask(client, tasks: Sequence[Task], progress: Progress | None = None,
                retries: int = 1, timings: dict | None = None) -> list[Outcome]:
    """Submit ``tasks`` to ``client`` (keys = task keys; ``_submit``) and collect them as they
    complete.

    Dependencies are passed as references, so the scheduler orders the work and moves only the
    small reports. Keys are the tasks' own (never a hash of their inputs): they write files.
    On interrupt the futures are cancelled. ``timings["submit"]`` (when given) grows by the
    seconds spent submitting.
    """
    from distributed import as_completed

    progress = progress or Progress(_stage_totals(tasks), enabled=False)
    clock = time.perf_counter()
    futures = _submit(client, tasks, retries)
    task_of = {futures[task.key].key: task for task in tasks}
    if timings is not None:
        timings["submit"] = timings.get("submit", 0.0) + time.perf_counter() - clock
    outcomes = []

    def lost(what: str) -> SchedulerLost:
        return SchedulerLost(f"lost the Dask scheduler {_address(client)}: {what} (client "
                             f"{client.status}); the finished work in OUT is kept, run the same "
                             "command again to resume once a scheduler is up")
    try:
        for future in as_completed(list(futures.values())):
            task = task_of[future.key]
            if future.status == "cancelled":
                raise lost(f"task {task.key} came back cancelled")
            if future.status == "finished":
                outcomes.append(Outcome(task, future.result(), None, time.time()))
            else:
                try:
                    error = future.exception()
                except Exception as exc:  # cancelled futures have no exception to fetch
                    error = exc
                outcomes.append(Outcome(task, None, error or RuntimeError(future.status),
                                        time.time()))
            progress.finished(outcomes[-1])
    except BaseException as exc:
        try:
            client.cancel(list(futures.values()))
        except Exception:          # a client whose scheduler is gone cannot cancel
            log.debug("could not cancel the remaining tasks", exc_info=True)
        if isinstance(exc, Exception) and not isinstance(exc, SchedulerLost) \
                and client.status != "running":
            # the connection broke while results were being fetched (a closed comm, a
            # cancelled wait): the same lost scheduler, seen from another call
            raise lost(f"{type(exc).__name__} while collecting results") from exc
        raise
    finally:
        futures.clear()
    return outcomes


def _address(client) -> str:
    try:
        return client.scheduler.address
    except AttributeError:
        return "(unknown address)"
