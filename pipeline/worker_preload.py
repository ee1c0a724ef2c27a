"""``dask worker ADDRESS --preload pipeline.worker_preload``: the worker imports torch, d2hc's
stages and the report's modules as it starts, before any run.

Without it each fresh worker imports torch and the stages when a run's driver registers
``pipeline.runner.cluster.WorkerSetup``, its task slot idle for the first seconds of the run
while the driver reads the scene on the same cores (on a 2-core AVX2 EPYC, 7.7 of the 11.8
idle slot-seconds of a 1,000-view ``bench/scale_10k.py`` run; 1.1 preloaded), and matplotlib
when the report task starts (half a second, the other slots idle). The run's setup (threads,
malloc) stays the plugin's.
"""

from __future__ import annotations


def dask_setup(worker=None) -> None:
    """Called by Dask when the worker starts (``--preload``); imports only."""
    import torch  # noqa: F401

    import pipeline.report  # noqa: F401  (matplotlib: half a second before the report task)
    import pipeline.stages.registry  # noqa: F401
