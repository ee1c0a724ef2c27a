"""The report stage: ``OUT/report.html`` (``pipeline.report``), written again whenever the run
computed something, after the driver recorded the run's outcome in ``OUT/run.json`` (the page
describes the finished run).

Key: "run"; downstream of every other stage. No fingerprint.
"""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline.run_folder import REPORT_FILE, REPORT_FILES_DIR
from pipeline.run_location import run_location
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import run_keyed

log = logging.getLogger("pipeline.stages")


def plan(run: PlanContext) -> list[Task]:
    """The report task, when this run computed something or the report is not done."""
    if not run.computed_anything and run.store.is_done("report", "run"):
        return []
    run.store.forget("report", "run")
    return [Task(task_key("report", "run", run.token), "report", ("run",), task, (run.ctx,))]


def task(ctx: RunContext, *after) -> TaskReport:
    """``OUT/report.html`` (``pipeline.report``); none for a run folder on object storage (the
    report reads a local folder: ``d2hc report`` on a local copy of it)."""
    from pipeline.report import write_report

    if not run_location(ctx.out).is_local:
        log.warning("no report for %s: the report is written for local run folders only (copy "
                    "the folder, then d2hc report COPY)", ctx.out)
        return run_keyed("report", "run", ctx, lambda store: {"path": None})
    return run_keyed("report", "run", ctx,
                     lambda store: {"path": str(write_report(ctx.out, ctx.registry))})


def _outputs(out: Path, config: dict) -> list[Output]:
    return [Output(out / REPORT_FILE, "run report (HTML)", "product"),
            Output(out / REPORT_FILES_DIR, "the report's images")]


STAGE = Stage(name="report", keyed_by="run", upstream="all", plan=plan, task=task,
              outputs=_outputs, reads_outcome=True)
