"""The tiled pipeline of ``d2hc run`` on Dask: plan (``plan``), stage functions run by workers
(``stages``; the rasters and the report in ``raster_stages``), the records they pass
(``tasks``), the tile plan and run-folder layout (``tileplan``), executors (``execute``),
clusters (``cluster``), the driver (``driver``), the run folder's status (``status``) and runs
fed with ground-truth depth (``true_depth``). See the README's "Where tasks run" for running on
clusters.
"""

from pipeline.runner.driver import RunSummary, StageStats, prepare_run, run_pipeline

__all__ = ["RunSummary", "StageStats", "prepare_run", "run_pipeline"]
