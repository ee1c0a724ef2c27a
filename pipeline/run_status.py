"""``d2hc status OUT``: where a run stands, read from the run folder alone (no scheduler).

Per stage: keys done / total, failed keys with their error, and the rate at which the current
(or last) run finishes keys: the tasks it runs at once (its task slots: the cluster's threads,
recorded in ``OUT/run.json`` when the driver started) over the mean task seconds per key of
that stage's tasks finished in this run (``OUT/tasks.jsonl``). A stage's remaining time is its
remaining keys at that rate; the run's is the sum over the stages (they share the slots; infer
on GPU workers has slots of its own and overlaps filter, so the longer of the two counts).
Stages that have no finished task in this run yet are named instead of estimated.

The stages, their keys and totals come from the registry it is handed
(``pipeline.stages.registry.REGISTRY``, or one with more stages). Outside ``pipeline.runner``
(it reads the folder through ``pipeline.run_folder``), so that the run report, which the
runner's last stage writes, can show it.
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.run_folder import (TASK_LOG_FILE, TilePlan, driver_alive, read_run_state,
                                 read_tile_plan)
from pipeline.run_location import run_location
from pipeline.stages.spec import Registry
from pipeline.store import FailureRecord, RunStore

_SCHEDULER_THREADS = re.compile(r"(\d+) workers, (\d+) threads")


@dataclass(frozen=True)
class StageStatus:
    """Keys done / total (None: not known yet), failed, the rate (keys per second) and the time
    left (seconds) at it."""

    stage: str
    done: int
    total: int | None
    failed: int
    rate_per_s: float | None
    eta_s: float | None


@dataclass(frozen=True)
class RunStatus:
    """A run folder's state: running / stopped (driver gone) / complete / incomplete / failed."""

    out: Path | str
    """The run folder (its URL on object storage)."""
    state: str
    started_unix: float | None
    elapsed_s: float | None
    stages: tuple[StageStatus, ...]
    failures: tuple[FailureRecord, ...]
    eta_s: float | None
    eta_unknown: tuple[str, ...] = ()
    """Stages whose remaining time is not known yet (no task of theirs finished in this run):
    not in ``eta_s``."""
    error: str | None = None


def stage_totals(registry: Registry, num_views: int, plan: TilePlan | None,
                 config: dict) -> dict[str, int | None]:
    """Keys each stage of ``registry`` has when complete (None: not known before the tile
    stage; ``Stage.total``). ``config`` is the run's resolved config as a dict
    (``RunStore.config``)."""
    return {stage.name: stage.total(num_views, plan, config) for stage in registry}


def run_task_lines(out: Path, started_unix: float | None) -> list[dict]:
    """The lines of ``OUT/tasks.jsonl`` that the run started at ``started_unix`` (driver clock,
    ``OUT/run.json``) appended; without a start, those of the last run in the file. Torn or
    unreadable lines (a full disk) are skipped."""
    lines = []
    try:
        data = run_location(out).read_bytes(TASK_LOG_FILE).decode("utf-8", errors="replace")
    except OSError:
        return []
    for text in data.split("\n"):
        try:
            line = json.loads(text)
        except ValueError:
            continue
        if isinstance(line, dict) and isinstance(line.get("run_started_unix"), (int, float)):
            lines.append(line)
    if started_unix is None:
        started_unix = max((line["run_started_unix"] for line in lines), default=0.0)
    return [line for line in lines if line["run_started_unix"] >= started_unix]


def task_slots(state: dict, lines: list[dict]) -> int:
    """Tasks the run's cluster runs at once: the threads ``OUT/run.json`` records when the
    driver started, else those of its scheduler line ("N workers, M threads"; 1 when
    synchronous), else (none yet: an adaptive cluster starting from 0) the workers seen
    finishing tasks in ``lines``; at least 1."""
    threads = state.get("threads")
    if not isinstance(threads, int) or threads < 1:
        scheduler = state.get("scheduler") or ""
        found = _SCHEDULER_THREADS.search(scheduler)
        threads = int(found.group(2)) if found else 1 if "synchronous" in scheduler else 0
    if threads < 1:
        threads = len({line.get("worker") for line in lines})
    return max(1, threads)


def seconds_per_key(lines: list[dict], stage: str) -> float | None:
    """Mean task seconds per key ``stage``'s tasks in ``lines`` computed (None: none did)."""
    tasks = [line for line in lines if line.get("stage") == stage and line.get("computed")]
    keys = sum(len(line["computed"]) for line in tasks)
    return sum(float(line.get("seconds", 0.0)) for line in tasks) / keys if keys else None


def _gpu_slots(state: dict, config: dict) -> int | None:
    """Infer's own task slots when it runs on GPU workers (``cluster.use_gpu``), else None."""
    gpus = state.get("gpu_workers")
    if config.get("cluster", {}).get("use_gpu") and isinstance(gpus, int) and gpus > 0:
        return gpus
    return None


def run_status(out: str | os.PathLike, registry: Registry) -> RunStatus:
    """Read the state of run folder ``out``, whose stages are ``registry``'s;
    FileNotFoundError when it holds no run store."""
    out = run_location(out).folder
    store = RunStore.open(out, registry)
    state = read_run_state(out) or {}
    started = state.get("started_unix")
    running = driver_alive(state)
    label = state.get("state", "unknown")
    if label == "running" and not running:
        label = "stopped"
    now = time.time()
    end = now if running else state.get("finished_unix") or now
    plan = read_tile_plan(out) if store.is_done("tile", "run") else None
    totals = stage_totals(registry, store.shape[0], plan, store.config)
    lines = run_task_lines(out, started)
    slots, gpu_slots = task_slots(state, lines), _gpu_slots(state, store.config)
    stages = []
    for stage, done, failed, _ in store.summary():
        per_key = seconds_per_key(lines, stage)
        stage_slots = gpu_slots if stage == "infer" and gpu_slots else slots
        rate = stage_slots / per_key if per_key else None
        total, eta = totals[stage], None
        if total is not None and done >= total:
            eta = 0.0
        elif rate and total is not None:
            eta = max(total - done - failed, 0) / rate
        stages.append(StageStatus(stage, done, total, failed, rate, eta))
    eta, unknown = None, ()
    if label == "running":
        known = {s.stage: s.eta_s for s in stages if s.eta_s is not None}
        unknown = tuple(s.stage for s in stages if s.eta_s is None)
        by_view = {s.name for s in registry if s.keyed_by == "view"}   # one graph: they overlap
        view = [known[s] for s in registry.names if s in by_view and s in known]
        eta = ((max(view) if gpu_slots else sum(view)) if view else 0.0) + sum(
            known.get(s.stage, 0.0) for s in stages if s.stage not in by_view)
    return RunStatus(out=out, state=label, started_unix=started,
                     elapsed_s=None if started is None else end - started, stages=tuple(stages),
                     failures=tuple(store.failures()), eta_s=eta, eta_unknown=unknown,
                     error=state.get("error"))


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "unknown"
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m{seconds % 60:02d}s" if seconds >= 3600 \
        else f"{seconds // 60}m{seconds % 60:02d}s"


def format_status(status: RunStatus, max_failures: int = 20) -> str:
    """The report ``d2hc status`` prints."""
    line = f"run {status.out}: {status.state}, elapsed {_duration(status.elapsed_s)}"
    if status.state == "running":
        line += f", estimated remaining {_duration(status.eta_s)}"
        if status.eta_unknown:
            line += f" plus {', '.join(status.eta_unknown)} (no task timed yet)"
    lines = [line]
    if status.error:
        lines.append(f"  error: {status.error}")
    lines.append(f"  {'stage':<7}{'done/total':>12}{'failed':>8}{'rate/s':>9}{'remaining':>11}")
    for s in status.stages:
        total = "?" if s.total is None else str(s.total)
        rate = "-" if s.rate_per_s is None else f"{s.rate_per_s:.2f}"
        eta = "-" if s.eta_s is None else _duration(s.eta_s)
        lines.append(f"  {s.stage:<7}{f'{s.done}/{total}':>12}{s.failed:>8}{rate:>9}{eta:>11}")
    if status.failures:
        lines.append(f"  failed ({len(status.failures)}):")
        for f in status.failures[:max_failures]:
            name = f.label or f.key
            lines.append(f"    {f.stage} {name}: {f.error}  [{f.time_utc} {f.host}:{f.pid}]")
        if len(status.failures) > max_failures:
            lines.append(f"    ... {len(status.failures) - max_failures} more")
    return "\n".join(lines)
