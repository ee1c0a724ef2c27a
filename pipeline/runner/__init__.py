"""The tiled pipeline of ``d2hc run`` on Dask: plan (``plan``), stage functions run by workers
(``stages``; the rasters and the report in ``raster_stages``), the records they pass
(``tasks``), executors (``execute``), clusters (``cluster``), the driver (``driver``) and runs
fed with ground-truth depth (``true_depth``). The run folder's file names and readers are in
``pipeline.run_folder``, its status in ``pipeline.run_status``, how clusters of this machine are
sized in ``pipeline.cluster_sizing``: modules outside this package, which the report and the
view-time estimate import without importing the runner. See the README's "Where tasks run"
for running on clusters.
"""

from pipeline.runner.driver import RunSummary, StageStats, prepare_run, run_pipeline

__all__ = ["RunSummary", "StageStats", "prepare_run", "run_pipeline"]
