"""The run report: ``OUT/report.html``, one static page about a run folder, with its images as
PNG files in ``OUT/report_files/``.

``write_report(OUT, registry)`` reads the folder as it is (the run's last stage calls it, and
``d2hc report OUT`` at any time, also while a run is going on or after it stopped):

- ``run.json`` (state, times, scheduler, per-stage wall seconds) and ``config.yaml``;
- ``store.zarr`` (views done per stage, filter masks, depth and probability maps, the merge
  record's point count, failure records);
- ``tasks.jsonl`` (one finished task per line: per-stage task totals, the worker Gantt chart);
- ``ortho.png``, ``dsm_hillshade.png``, ``rasters/coverage.npy``, ``eval.json``;
- the products' sizes (merged PLY / LAZ, ``dsm.tif``, ``ortho.tif``).

A section whose input is missing says so in one line; a section that fails on a damaged input
shows the error in its place (and logs it) so the rest of the page is still written. The page
has inline CSS, no scripts and no resource outside the run folder. Writing order: the PNGs
(each atomically), then the page (atomically), then PNGs of earlier reports the new page does
not show are removed; a reader sees either the old page or the new one with its images.

The report reads the folder through ``pipeline.run_folder`` and ``pipeline.run_status``; the
stages, their product files and keys come from the registry it is handed (the report stage
passes the run's, ``d2hc report`` ``pipeline.stages.registry.REGISTRY``). It imports nothing
from ``pipeline.runner`` or the stage modules, one of which calls it.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from pipeline.io.atomic import write_text_atomic
from pipeline.report.html import Markup, missing, page
from pipeline.report.inputs import latest_run, read_task_records
from pipeline.report.sections import SECTIONS, Images, RunFolder, header, page_title
from pipeline.run_folder import (REPORT_FILE, REPORT_FILES_DIR, RUN_STATE_FILE, TASK_LOG_FILE,
                                 read_run_state)
from pipeline.run_status import run_status
from pipeline.stages.spec import Registry
from pipeline.store import RunStore

log = logging.getLogger("d2hc.report")


class NoRunError(FileNotFoundError):
    """The folder holds no d2hc run (neither run.json nor store.zarr)."""


def open_run_folder(out: str | os.PathLike, registry: Registry) -> RunFolder:
    """Read run.json, the store and tasks.jsonl of ``out`` (stages: ``registry``) once for all
    sections.

    ``NoRunError`` when ``out`` is not a folder or holds neither ``run.json`` nor a store.
    """
    out = Path(out)
    if not out.is_dir():
        raise NoRunError(f"{out}: no such run folder")
    state, state_error = None, None
    try:
        state = read_run_state(out)
    except ValueError as exc:
        state_error = str(exc)
    has_state = state is not None or state_error is not None
    try:
        store = RunStore.open(out, registry)
    except FileNotFoundError:
        store = None
    if store is None and not has_state:
        raise NoRunError(f"{out} holds no d2hc run (no {RUN_STATE_FILE} and no store.zarr)")
    status, status_error = None, None
    if store is not None and state_error is None:
        try:
            status = run_status(out, registry)
        except ValueError as exc:   # an unreadable tile plan, say: the rest can still be shown
            status_error = str(exc)
    loaded = read_task_records(out / TASK_LOG_FILE)
    tasks, earlier, bad = None, 0, 0
    if loaded is not None:
        records, bad = loaded
        since = (state or {}).get("started_unix")
        tasks, earlier = latest_run(records, None if since is None else float(since))
    return RunFolder(out=out, registry=registry, state=state, state_error=state_error,
                     store=store, status=status,
                     status_error=status_error, tasks=tasks, earlier_runs=earlier,
                     bad_task_lines=bad)


def write_report(out: str | os.PathLike, registry: Registry) -> Path:
    """Write ``OUT/report.html`` and its images for a run of ``registry``'s stages; returns
    the page's path.

    ``NoRunError`` (a FileNotFoundError) when ``out`` holds no run.
    """
    run = open_run_folder(out, registry)
    images = Images(run.out / REPORT_FILES_DIR)
    sections = [(anchor, title, _build(title, build, run, images))
                for anchor, title, build in SECTIONS]
    path = run.out / REPORT_FILE
    write_text_atomic(path, page(page_title(run), header(run), sections))
    _remove_stale(images)
    log.info("wrote %s with %d images in %s", path, len(images.names), images.folder)
    return path


def _build(title: str, build, run: RunFolder, images: Images) -> Markup:
    try:
        return build(run, images)
    except Exception as exc:   # one damaged input must not cost the whole page
        log.warning("report section %s failed: %s: %s", title, type(exc).__name__, exc)
        return missing(f"This section could not be built: {type(exc).__name__}: {exc}")


def _remove_stale(images: Images) -> None:
    """Remove PNGs of earlier reports that the new page does not show (not other writers'
    temporary files, which start with a dot)."""
    if not images.folder.is_dir():
        return
    keep = set(images.names)
    for entry in images.folder.iterdir():
        if entry.suffix == ".png" and not entry.name.startswith(".") and entry.name not in keep:
            entry.unlink(missing_ok=True)


__all__ = ["NoRunError", "open_run_folder", "write_report"]
