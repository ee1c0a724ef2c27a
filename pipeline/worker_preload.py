"""``dask worker ADDRESS --preload pipeline.worker_preload``: the worker imports torch, d2hc's
stages and what their tasks import when they first run (the scene readers, the LAS writer,
the report's modules) as it starts, before any run.

Without it each fresh worker imports torch and the stages when a run's driver registers
``pipeline.runner.cluster.WorkerSetup``, its task slot idle for the first seconds of the run
while the driver reads the scene on the same cores (on a 2-core AVX2 EPYC, 7.7 of the 11.8
idle slot-seconds of a 1,000-view ``bench/scale_10k.py`` run; 1.1 preloaded), and the rest
when a task first needs them (matplotlib half a second before the report task, with the other
slots idle). The run's setup (threads, malloc) stays the plugin's.
"""

from __future__ import annotations


def dask_setup(worker=None) -> None:
    """Called by Dask when the worker starts (``--preload``); imports only."""
    import torch  # noqa: F401

    import pipeline.io.las  # noqa: F401  (laspy: a tenth of a second before the merge task)
    import pipeline.report  # noqa: F401  (matplotlib: half a second before the report task)
    import pipeline.scene.readers  # noqa: F401  (a quarter second of each worker's first task)
    import pipeline.stages.registry  # noqa: F401
