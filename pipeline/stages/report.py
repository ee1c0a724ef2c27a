"""The report stage: ``OUT/report.html`` (``pipeline.report``), written again whenever the run
computed something, after the driver recorded the run's outcome in ``OUT/run.json`` (the page
describes the finished run).

Key: "run"; downstream of every other stage. No fingerprint.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.run_folder import REPORT_FILE, REPORT_FILES_DIR
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import run_keyed


def plan(run: PlanContext) -> list[Task]:
    """The report task, when this run computed something or the report is not done."""
    if not run.computed_anything and run.store.is_done("report", "run"):
        return []
    run.store.forget("report", "run")
    return [Task(task_key("report", "run", run.token), "report", ("run",), task, (run.ctx,))]


def task(ctx: RunContext, *after) -> TaskReport:
    """``OUT/report.html`` (``pipeline.report``)."""
    from pipeline.report import write_report

    return run_keyed("report", "run", ctx,
                     lambda store: {"path": str(write_report(ctx.out, ctx.registry))})


def _outputs(out: Path, config: dict) -> list[Output]:
    return [Output(out / REPORT_FILE, "run report (HTML)", "product"),
            Output(out / REPORT_FILES_DIR, "the report's images")]


STAGE = Stage(name="report", keyed_by="run", upstream="all", plan=plan, task=task,
              outputs=_outputs, reads_outcome=True)
