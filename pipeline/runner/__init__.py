"""The tiled pipeline of ``d2hc run`` on Dask: plan (``plan``), stage functions run by workers
(``stages``), executors (``execute``), clusters (``cluster``), the driver (``driver``) and the
run folder's status (``status``). See the README's "Where tasks run" for running on clusters.
"""

from pipeline.runner.driver import RunSummary, StageStats, prepare_run, run_pipeline

__all__ = ["RunSummary", "StageStats", "prepare_run", "run_pipeline"]
