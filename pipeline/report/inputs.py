"""Reading what the run report shows from a run folder: task records, per-stage and per-worker
totals, the filter's kept share per view, coverage statistics and the products present.

Every reader returns None (or an empty result) when its input does not exist, so the page can
say what is missing instead of failing. Large inputs are read in bounded pieces: masks one view
at a time, the coverage raster in row blocks.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.run_folder import EVAL_FILE

MAX_FILTER_VIEWS = 1000
"""At most this many views (evenly spaced) are read for the filter's kept share."""
_COVERAGE_BLOCK_CELLS = 1 << 22


def read_json(path: Path) -> dict | None:
    """The JSON object in ``path``, or None when the file does not exist.

    ValueError naming the file when it exists but holds no JSON object.
    """
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except ValueError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


# --- task records ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskRecord:
    """One line of ``OUT/tasks.jsonl``: a finished task (times in epoch seconds, worker clock)."""

    stage: str
    key: str
    computed: int
    skipped: int
    failed: int
    seconds: float
    started: float
    worker: str
    peak_rss_mb: float
    num_points: int
    run_started_unix: float | None

    @property
    def finished(self) -> float:
        return self.started + self.seconds


def _count(value) -> int:
    return len(value) if isinstance(value, (list, tuple)) else 0


def _record(data) -> TaskRecord | None:
    if not isinstance(data, dict):
        return None
    try:
        seconds, started = float(data["seconds"]), float(data["started"])
        stage = str(data["stage"])
    except (KeyError, TypeError, ValueError):
        return None
    if not (math.isfinite(seconds) and math.isfinite(started)) or seconds < 0:
        return None
    run = data.get("run_started_unix")
    return TaskRecord(stage=stage, key=str(data.get("key", "")),
                      computed=_count(data.get("computed")), skipped=_count(data.get("skipped")),
                      failed=_count(data.get("failed")), seconds=seconds, started=started,
                      worker=str(data.get("worker") or "unknown"),
                      peak_rss_mb=float(data.get("peak_rss_mb") or 0.0),
                      num_points=int(data.get("num_points") or 0),
                      run_started_unix=None if run is None else float(run))


def read_task_records(path: Path) -> tuple[list[TaskRecord], int] | None:
    """(records, number of unreadable lines) of a ``tasks.jsonl``; None when it does not exist.

    A line that is not a JSON object with ``stage``, ``seconds`` and ``started`` (a torn last
    line of a file still being appended to, say) is counted, not fatal.
    """
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return None
    records, bad = [], 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            record = _record(json.loads(line))
        except ValueError:
            record = None
        if record is None:
            bad += 1
        else:
            records.append(record)
    return records, bad


def latest_run(records: list[TaskRecord], since: float | None = None
               ) -> tuple[list[TaskRecord], int]:
    """(records of the folder's current run, how many earlier runs the file also holds).

    Runs are told apart by ``run_started_unix``. With ``since`` (run.json's ``started_unix``),
    the current run's records are those whose run started then or later (the driver stamps
    its tasks at or after the time in run.json), possibly none yet; without it, the latest
    run's. Records without ``run_started_unix`` count as the current run's.
    """
    starts = sorted({r.run_started_unix for r in records if r.run_started_unix is not None})
    if since is None:
        current = set(starts[-1:])
    else:
        current = {t for t in starts if t >= since - 1e-3}
    return ([r for r in records if r.run_started_unix is None or r.run_started_unix in current],
            len(starts) - len(current))


@dataclass(frozen=True)
class StageTasks:
    """Totals of one stage's task records."""

    tasks: int
    seconds: float
    computed: int
    skipped: int
    failed: int
    peak_rss_mb: float


def stage_task_totals(records: list[TaskRecord]) -> dict[str, StageTasks]:
    """Per stage (in order of first appearance): task count, seconds inside tasks, keys
    computed / skipped / failed, and the highest peak RSS a task of it reported."""
    out: dict[str, StageTasks] = {}
    for r in records:
        s = out.get(r.stage, StageTasks(0, 0.0, 0, 0, 0, 0.0))
        out[r.stage] = StageTasks(s.tasks + 1, s.seconds + r.seconds, s.computed + r.computed,
                                  s.skipped + r.skipped, s.failed + r.failed,
                                  max(s.peak_rss_mb, r.peak_rss_mb))
    return out


@dataclass(frozen=True)
class WorkerUse:
    """One worker's share of the run's task span: seconds with at least one task running."""

    worker: str
    tasks: int
    busy_s: float
    share: float


def _union_length(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, -math.inf
    for a, b in sorted(intervals):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def task_span(records: list[TaskRecord]) -> tuple[float, float]:
    """(first start, last finish) over ``records`` (which must not be empty)."""
    return min(r.started for r in records), max(r.finished for r in records)


def worker_use(records: list[TaskRecord]) -> list[WorkerUse]:
    """Per worker (sorted by name): tasks, busy seconds (overlapping tasks of a multi-threaded
    worker counted once) and busy share of the span from the first task's start to the last
    task's end, over all workers."""
    if not records:
        return []
    first, last = task_span(records)
    span = last - first
    lanes: dict[str, list[tuple[float, float]]] = {}
    for r in records:
        lanes.setdefault(r.worker, []).append((r.started, r.finished))
    out = []
    for worker in sorted(lanes):
        busy = _union_length(lanes[worker])
        out.append(WorkerUse(worker, len(lanes[worker]), busy, busy / span if span > 0 else 1.0))
    return out


# --- store-derived numbers ------------------------------------------------------------------------
def evenly_spaced(items: list, count: int) -> list:
    """At most ``count`` of ``items``, evenly spaced, first and last included."""
    if len(items) <= count:
        return list(items)
    if count <= 1:
        return list(items[:count])
    picks = np.unique(np.round(np.linspace(0, len(items) - 1, count)).astype(int))
    return [items[i] for i in picks]


def filter_kept_shares(store, views: list[int], block_bytes: int = 64 << 20
                       ) -> tuple[list[int], np.ndarray, list[str]]:
    """(views read, the share of each one's pixels the filter kept, errors of views whose mask
    could not be read). Masks are read a block of views at a time (``RunStore.read_views``,
    at most ``block_bytes`` of them); a block with an unreadable mask is read again view by
    view, so that one bad chunk costs only its own view."""
    from pipeline.store import CorruptChunkError

    def masks(block: list[int]) -> list[tuple[int, np.ndarray]]:
        try:
            return list(zip(block, store.read_views("mask", block)))
        except CorruptChunkError:
            pass
        readable = []
        for v in block:
            try:
                readable.append((v, store.read("mask", v)))
            except CorruptChunkError as exc:
                errors.append(str(exc))
        return readable

    _, height, width = store.shape
    size = max(1, block_bytes // max(1, height * width))
    read, shares, errors = [], [], []
    for start in range(0, len(views), size):
        for v, mask in masks(views[start:start + size]):
            read.append(v)
            shares.append(np.count_nonzero(mask) / mask.size)
    return read, np.asarray(shares, dtype=np.float64), errors


def view_label(store, stage: str, view: int) -> str:
    """The view's name from its done marker (``label``), else ``view <index>``."""
    record = store.done_record(stage, view) or {}
    return str(record.get("label") or f"view {view}")


@dataclass(frozen=True)
class CoverageStats:
    """Of a coverage raster: cells, share with at least one view, most views, median over
    covered cells (None when no cell is covered)."""

    cells: int
    covered_share: float
    max_views: int
    median_views: float | None


def coverage_stats(coverage: np.ndarray) -> CoverageStats:
    """Exact statistics of a (H, W) unsigned-integer coverage raster, read in row blocks (a
    memory-mapped array is never loaded whole)."""
    if coverage.ndim != 2 or coverage.dtype.kind not in "ui":
        raise ValueError(f"coverage raster must be (H, W) integers, got {coverage.dtype} of shape "
                         f"{coverage.shape}")
    rows = max(1, _COVERAGE_BLOCK_CELLS // max(1, coverage.shape[1]))
    hist = np.zeros(1, dtype=np.int64)
    for start in range(0, coverage.shape[0], rows):
        block = np.asarray(coverage[start:start + rows]).ravel()
        if block.size == 0:
            continue
        if block.min() < 0:
            raise ValueError("coverage raster holds negative counts")
        counts = np.bincount(block.astype(np.int64, copy=False))
        if len(counts) > len(hist):
            hist = np.pad(hist, (0, len(counts) - len(hist)))
        hist[:len(counts)] += counts
    cells = int(hist.sum())
    covered = cells - int(hist[0])
    if covered == 0:
        return CoverageStats(cells, 0.0, 0, None)
    max_views = int(np.flatnonzero(hist)[-1])
    cumulative = np.cumsum(hist[1:])
    lo = int(np.searchsorted(cumulative, (covered - 1) // 2, side="right")) + 1
    hi = int(np.searchsorted(cumulative, covered // 2, side="right")) + 1
    return CoverageStats(cells, covered / cells, max_views, (lo + hi) / 2)


# --- products -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Product:
    """A product file of the run: its path relative to OUT, what it is, size (None: absent) and
    point count (clouds, when the merge record has one)."""

    name: str
    what: str
    size_bytes: int | None
    num_points: int | None = None


def products(out: Path, config: dict, registry, store=None) -> list[Product]:
    """The product and aux files (``pipeline.stages.spec.Output``) the stages of ``registry``
    write for the run's config (``config``: the resolved config as a dict, as in
    ``RunStore.config``; {} = the defaults), in run order, absent ones with ``size_bytes``
    None, but not the report's own; then ``eval.json`` when present. Counted outputs (the
    merged clouds) carry the point count of their stage's done marker in ``store``."""
    out_list = []
    for stage in registry:
        if stage.reads_outcome:      # the report itself
            continue
        record = None
        for output in stage.outputs(out, config):
            if output.role not in ("product", "aux"):
                continue
            size = output.path.stat().st_size if output.path.is_file() else None
            count = None
            if output.counted and size is not None and store is not None:
                record = record or store.done_record(stage.name, "run") or {}
                count = None if record.get("num_points") is None else int(record["num_points"])
            out_list.append(Product(output.path.relative_to(out).as_posix(), output.what, size,
                                    count))
    if (out / EVAL_FILE).is_file():
        out_list.append(Product(EVAL_FILE, "quality evaluation (d2hc eval)",
                                (out / EVAL_FILE).stat().st_size))
    return out_list
