"""Shared settings and helpers of the ``d2hc run`` tests (``test_run_*.py``)."""

from __future__ import annotations

import numpy as np

from pipeline.config import load_run_config
from pipeline.stages.registry import REGISTRY

# Fast and deterministic: the plane sweep at D=24 on 128x96 views, one torch thread per worker.
RUN_SETTINGS = ("model.estimator=planesweep", "model.depth.num_depths=24", "model.torch_threads=1",
                "cluster.n_workers=2", "cluster.threads_per_worker=1",
                "cluster.dashboard_address=null", "cluster.infer_views_per_task=2",
                "cluster.filter_views_per_task=2")


def run_config(*extra: str):
    """The tests' run config plus ``extra`` ``key=value`` overrides."""
    return load_run_config(None, list(RUN_SETTINGS) + list(extra))


def run_args(*extra: str) -> list[str]:
    """``--set`` arguments of the tests' run config (for ``d2hc run`` command lines)."""
    return [a for s in RUN_SETTINGS + extra for a in ("--set", s)]


def store_arrays(out) -> dict[str, np.ndarray]:
    """Every per-view array of a finished run, stacked (V, ...)."""
    from pipeline.store import RunStore

    store = RunStore.open(out, REGISTRY)
    return {a.name: np.stack([store.read(a.name, v) for v in range(store.shape[0])])
            for a in REGISTRY.arrays}

