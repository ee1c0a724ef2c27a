"""How a cluster of this machine shares out its CPUs: the workers and threads of a LocalCluster,
and the torch threads one task gets.

Outside ``pipeline.runner`` (which starts the clusters, ``pipeline.runner.cluster``) so that the
view-time estimate (``pipeline.view_cost``), which the driver prints, reads the same numbers
without importing the runner.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.config import ClusterSection

SYNCHRONOUS = "synchronous"
"""``cluster.scheduler_address`` that runs every task in the driver's process."""
_MEMORY_PER_WORKER = 3 << 30   # bytes a worker needs at least, for sizing LocalClusters


def usable_cpus() -> int:
    """CPUs this process may run on (affinity and cgroup limits included)."""
    from dask.system import CPU_COUNT

    return int(CPU_COUNT)


@dataclass(frozen=True)
class LocalSizing:
    """Worker processes, task slots per worker and torch threads per worker of a LocalCluster."""

    n_workers: int
    threads_per_worker: int
    torch_threads: int


def task_torch_threads(cluster: ClusterSection, torch_threads: int) -> int:
    """torch threads a task gets when it runs on this machine: ``model.torch_threads`` when set,
    else all CPUs (synchronous) or the CPUs shared out as for a LocalCluster (``local_sizing``;
    an external cluster's workers share out their own hosts' CPUs the same way)."""
    if torch_threads:
        return int(torch_threads)
    if cluster.scheduler_address == SYNCHRONOUS:
        return usable_cpus()
    return local_sizing(cluster, 0).torch_threads


def local_sizing(cluster: ClusterSection, torch_threads: int, cpus: int | None = None,
                 memory_bytes: int | None = None) -> LocalSizing:
    """Size a LocalCluster: ``n_workers`` 0 means one worker per CPU, at most one per 3 GB of
    memory; torch threads (``model.torch_threads``, 0 = share the CPUs out) per worker."""
    import psutil

    cpus = cpus or usable_cpus()
    memory_bytes = memory_bytes or psutil.virtual_memory().total
    workers = cluster.n_workers or max(1, min(cpus // cluster.threads_per_worker,
                                              memory_bytes // _MEMORY_PER_WORKER))
    most = max(workers, cluster.adapt_max or 0)
    threads = torch_threads or max(1, cpus // (most * cluster.threads_per_worker))
    return LocalSizing(int(workers), cluster.threads_per_worker, int(threads))
