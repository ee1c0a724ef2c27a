"""Running the stages of ``d2hc run`` on Dask: the driver (``driver``: one loop over the stage
registry, ``pipeline.stages``), executors (``execute``), clusters (``cluster``) and runs fed
with ground-truth depth (``true_depth``). What each stage plans and does, and the records
tasks pass, are in ``pipeline.stages``. The run folder's file names and readers are in
``pipeline.run_folder``, its status in ``pipeline.run_status``, how clusters of this machine are
sized in ``pipeline.cluster_sizing``: modules outside this package, which the report and the
view-time estimate import without importing the runner. See the README's "Where tasks run"
for running on clusters.
"""

from pipeline.runner.driver import RunSummary, StageStats, prepare_run, run_pipeline

__all__ = ["RunSummary", "StageStats", "prepare_run", "run_pipeline"]
