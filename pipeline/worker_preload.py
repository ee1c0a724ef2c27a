"""``dask worker ADDRESS --preload pipeline.worker_preload``: the worker imports torch and d2hc's
stages as it starts, before any run, instead of when a run's driver registers
``pipeline.runner.cluster.WorkerSetup`` (then each fresh worker spends the first seconds of
the run importing, with its task slot idle, while the driver reads the scene on the same
cores: on a 2-core AVX2 EPYC, 7.7 of the 11.8 idle slot-seconds of a 1,000-view
``bench/scale_10k.py`` run; 1.1 preloaded). The run's setup (threads, malloc) stays the
plugin's.
"""

from __future__ import annotations


def dask_setup(worker=None) -> None:
    """Called by Dask when the worker starts (``--preload``); imports only."""
    import torch  # noqa: F401

    import pipeline.stages.registry  # noqa: F401
