"""``d2hc status OUT``: where a run stands, read from the run folder alone (no scheduler).

Per stage: keys done / total, failed keys with their error, and the rate at which the current
(or last) run has been marking keys done, from the done markers' modification times; the
estimated time left for a stage is its remaining keys at that rate. Infer and filter run side
by side, so the run's estimate is the longer of the two plus the tile-keyed stages' estimates;
stages that have not started yet are named instead of estimated.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.runner.driver import driver_alive, read_run_state
from pipeline.runner.tileplan import read_tile_plan, stage_totals
from pipeline.store import STAGES, FailureRecord, RunStore


@dataclass(frozen=True)
class StageStatus:
    """Keys done / total (None: not known yet), failed, and the recent rate (keys per second)."""

    stage: str
    done: int
    total: int | None
    failed: int
    rate_per_s: float | None
    eta_s: float | None


@dataclass(frozen=True)
class RunStatus:
    """A run folder's state: running / stopped (driver gone) / complete / incomplete / failed."""

    out: Path
    state: str
    started_unix: float | None
    elapsed_s: float | None
    stages: tuple[StageStatus, ...]
    failures: tuple[FailureRecord, ...]
    eta_s: float | None
    eta_unknown: tuple[str, ...] = ()
    """Stages whose remaining time is not known yet (not started): not in ``eta_s``."""
    error: str | None = None


def _recent_marker_times(folder: Path, since: float) -> list[float]:
    if not folder.is_dir():
        return []
    times = []
    for entry in os.scandir(folder):
        if entry.name.endswith(".json") and not entry.name.startswith("."):
            mtime = entry.stat().st_mtime
            if mtime >= since:
                times.append(mtime)
    return sorted(times)


def run_status(out: str | os.PathLike) -> RunStatus:
    """Read the state of run folder ``out``; FileNotFoundError when it holds no run store."""
    out = Path(out)
    store = RunStore.open(out)
    state = read_run_state(out) or {}
    started = state.get("started_unix")
    running = driver_alive(state)
    label = state.get("state", "unknown")
    if label == "running" and not running:
        label = "stopped"
    now = time.time()
    end = now if running else state.get("finished_unix") or now
    plan = read_tile_plan(out) if store.is_done("tile", "run") else None
    totals = stage_totals(store.shape[0], plan, store.config)
    stages = []
    for spec, (stage, done, failed, _) in zip(STAGES, store.summary()):
        times = _recent_marker_times(out / "done" / stage, started or 0.0)
        rate = eta = None
        if len(times) >= 2 and times[-1] > times[0]:
            rate = (len(times) - 1) / (times[-1] - times[0])
        total = totals[stage]
        if total is not None and done >= total:
            eta = 0.0
        elif rate and total is not None:
            eta = (total - done - failed) / rate
        stages.append(StageStatus(stage, done, total, failed, rate, eta))
    eta, unknown = None, ()
    if label == "running":
        known = {s.stage: s.eta_s for s in stages if s.eta_s is not None}
        unknown = tuple(s.stage for s in stages if s.eta_s is None)
        view = [known[s] for s in ("infer", "filter") if s in known]
        eta = (max(view) if view else 0.0) + sum(known.get(s.stage, 0.0) for s in stages
                                                 if s.stage not in ("infer", "filter"))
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
            line += f" plus {', '.join(status.eta_unknown)} (not started)"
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
