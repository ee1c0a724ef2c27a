"""Where tasks run: a LocalCluster sized to the machine (``pipeline.cluster_sizing``), an
existing scheduler, or this process.

Every worker gets the ``WorkerSetup`` plugin, also workers that join later (adaptive scaling,
workers added to an external cluster): Dask's nanny starts worker processes with
OMP_NUM_THREADS=1, so torch would run one thread per worker unless told otherwise, and with
MALLOC_TRIM_THRESHOLD_=65536, which makes torch's large temporaries cost page faults.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
from collections.abc import Iterator

from distributed.diagnostics.plugin import WorkerPlugin

from pipeline.cluster_sizing import SYNCHRONOUS, local_sizing, usable_cpus
from pipeline.config import TLS_FIELDS, ClusterSection
from pipeline.runner.execute import SchedulerLost

log = logging.getLogger(__name__)


class WorkerSetup(WorkerPlugin):
    """Prepare every worker for the stage tasks: glibc's malloc keeps freed memory
    (``pipeline.runtime.tune_malloc``), and torch's intra-op threads are ``torch_threads``, or
    when 0 the host's CPUs divided among its task slots (the worker's threads times
    ``workers_per_host``)."""

    name = "d2hc-worker-setup"

    def __init__(self, torch_threads: int, workers_per_host: int = 1):
        self.torch_threads = int(torch_threads)
        self.workers_per_host = max(1, int(workers_per_host))

    def setup(self, worker) -> None:
        import torch

        from pipeline.runtime import tune_malloc

        tune_malloc()
        slots = max(1, worker.state.nthreads) * self.workers_per_host
        torch.set_num_threads(self.torch_threads or max(1, usable_cpus() // slots))
        # the stages' modules, which a worker's first task of each stage would otherwise
        # import on the run's critical path (the driver registers this plugin while it reads
        # the scene, so these imports overlap its preparation)
        import pipeline.stages.registry  # noqa: F401


def workers_per_host(client) -> int:
    """The most worker processes any host of ``client``'s cluster runs now (at least 1)."""
    hosts: dict[str, int] = {}
    for w in client.scheduler_info().get("workers", {}).values():
        hosts[w.get("host", "")] = hosts.get(w.get("host", ""), 0) + 1
    return max(hosts.values(), default=1)


def dashboard_address(cluster: ClusterSection) -> str | None:
    """The dashboard's address with an explicit host: a bare ":PORT" means the cluster's host
    (127.0.0.1 by default), not every interface as it would for Dask."""
    address = cluster.dashboard_address
    if address and address.startswith(":"):
        return f"{cluster.host}{address}"
    return address


def tls_security(cluster: ClusterSection):
    """``distributed.Security`` for a ``tls://`` scheduler (None for any other address);
    ValueError naming the field whose PEM file is missing or unreadable."""
    import ssl

    from distributed import Security

    if not (cluster.scheduler_address or "").startswith("tls://"):
        return None
    files = {name: getattr(cluster, name) for name in TLS_FIELDS}
    for name, path in files.items():
        if not os.path.isfile(path):
            raise ValueError(f"cluster.{name}: {path} is not a file; expected a PEM file")
    try:
        context = ssl.create_default_context(cafile=files["tls_ca_file"])
        context.load_cert_chain(files["tls_cert_file"], files["tls_key_file"])
    except (ssl.SSLError, ValueError) as exc:
        raise ValueError(f"cluster.tls_ca_file / tls_cert_file / tls_key_file "
                         f"({', '.join(files.values())}): not a usable CA, certificate and key "
                         f"({exc})") from exc
    return Security(tls_ca_file=files["tls_ca_file"], tls_client_cert=files["tls_cert_file"],
                    tls_client_key=files["tls_key_file"], require_encryption=True)


@contextlib.contextmanager
def connect(cluster: ClusterSection):
    """A Client of the scheduler at ``cluster.scheduler_address``; ValueError within
    ``connect_timeout_s`` when none answers there."""
    from distributed import Client

    address = cluster.scheduler_address
    security = tls_security(cluster)
    try:
        client = Client(address, timeout=cluster.connect_timeout_s, security=security)
    except (OSError, TimeoutError) as exc:
        hint = ("; with TLS also that cluster.tls_ca_file signed the scheduler's certificate and "
                "the scheduler's CA signed cluster.tls_cert_file" if security else "")
        raise ValueError(f"--scheduler {address}: no Dask scheduler answered within "
                         f"{cluster.connect_timeout_s:g} s ({type(exc).__name__}); check the address "
                         "and port, and that `dask scheduler` runs there and is reachable"
                         f"{hint} (cluster.connect_timeout_s sets the wait)") from exc
    lost = False
    try:
        yield client
    except SchedulerLost:
        lost = True
        raise
    finally:      # after a lost scheduler, closing cancels the client's reconnect, which it logs
        quiet = logging.getLogger("distributed.client")
        level = quiet.level
        if lost:
            quiet.setLevel(logging.CRITICAL)
        try:
            client.close()
        finally:
            quiet.setLevel(level)


class BackgroundClient:
    """``open_client`` entered on a thread of its own for an external scheduler
    (``cluster.scheduler_address``), so that connecting and the workers' set-up (the
    ``WorkerSetup`` plugin: torch and the stages' imports) overlap the driver's preparation of
    the run. Used as a context manager it waits for the client (raising what stopped it) and
    leaves ``open_client`` on exit; ``abandon()`` leaves it when the run stops before using it.
    """

    def __init__(self, cluster: ClusterSection, torch_threads: int):
        from concurrent.futures import ThreadPoolExecutor

        self._stack = contextlib.ExitStack()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="d2hc-connect")
        self._future = self._pool.submit(self._stack.enter_context,
                                         open_client(cluster, torch_threads))
        self._pool.shutdown(wait=False)

    def __enter__(self):
        return self._future.result()

    def __exit__(self, *exc_info) -> bool:
        return bool(self._stack.__exit__(*exc_info))

    def abandon(self) -> None:
        """Wait for the connection (any error it met is dropped: the run's own is the one to
        tell), then close it."""
        try:
            self._future.result()
        except BaseException:        # noqa: BLE001 - nothing was entered, nothing to close
            return
        self._stack.close()


@contextlib.contextmanager
def open_client(cluster: ClusterSection, torch_threads: int) -> Iterator[object | None]:
    """A ``distributed.Client`` for the configured cluster (None for ``synchronous``).

    Without ``scheduler_address`` a LocalCluster of worker processes is started (and closed on
    exit); with ``adapt_min``/``adapt_max`` it scales adaptively. With an address the client
    connects to that scheduler; its workers are the cluster's business.
    """
    from distributed import Client, LocalCluster

    if cluster.scheduler_address == SYNCHRONOUS:
        import torch

        torch.set_num_threads(torch_threads or usable_cpus())
        yield None
        return
    if cluster.scheduler_address:
        if cluster.adapt_min is not None:
            raise ValueError("--adapt scales a LocalCluster; with --scheduler, scale the external "
                             "cluster itself (dask-jobqueue / dask-kubernetes adapt())")
        with connect(cluster) as client:
            client.register_plugin(WorkerSetup(torch_threads, workers_per_host(client)))
            yield client
        return
    sizing = local_sizing(cluster, torch_threads)
    extra = {"resources": {"GPU": 1}} if cluster.use_gpu else {}
    start = cluster.adapt_min if cluster.adapt_min is not None else sizing.n_workers
    with LocalCluster(n_workers=start, threads_per_worker=sizing.threads_per_worker,
                      processes=True, memory_limit=cluster.memory_limit, host=cluster.host,
                      dashboard_address=dashboard_address(cluster), **extra) as local:
        adaptive = None
        try:
            if cluster.adapt_min is not None:
                adaptive = local.adapt(minimum=cluster.adapt_min, maximum=cluster.adapt_max)
            with Client(local) as client:
                client.register_plugin(WorkerSetup(sizing.torch_threads))
                yield client
        finally:
            if adaptive is not None:   # or it would start workers again as these close
                adaptive.stop()
            close_local_workers(local)


WORKER_EXIT_S = 20.0
"""How long a LocalCluster worker process may take to exit when the run ends. Dask's nanny
kills it after 4 s with a warning, but a process that has loaded and compiled the network needs
about 2 s on an idle CPU just to tear its interpreter down (torch, dynamo, inductor)."""


def close_local_workers(local, timeout_s: float = WORKER_EXIT_S) -> None:
    """Close every worker (nanny) of the LocalCluster ``local``, giving each process
    ``timeout_s`` to exit before its nanny kills it."""
    import asyncio

    if local.status.name in ("closing", "closed"):
        return

    async def close_all():
        await asyncio.gather(*(nanny.close(timeout=timeout_s, reason="d2hc run finished")
                               for nanny in list(local.workers.values())),
                             return_exceptions=True)

    local.sync(close_all)


def task_slots(client) -> dict[str, int]:
    """The cluster's workers now, the tasks they run at once (threads) and the workers with the
    resource GPU; synchronous (None): one of each but GPUs."""
    if client is None:
        return {"workers": 1, "threads": 1, "gpu_workers": 0}
    workers = client.scheduler_info().get("workers", {})
    return {"workers": len(workers),
            "threads": sum(w.get("nthreads", 0) for w in workers.values()),
            "gpu_workers": sum(1 for w in workers.values()
                               if w.get("resources", {}).get("GPU", 0) > 0)}


def describe_client(client) -> str:
    """One line: scheduler, workers and dashboard (or why there is none)."""
    if client is None:
        return "scheduler: synchronous (every task in this process)"
    info = client.scheduler_info()
    slots = task_slots(client)
    line = (f"scheduler: {client.scheduler.address}, {slots['workers']} workers, "
            f"{slots['threads']} threads")
    link = client.dashboard_link if importlib.util.find_spec("bokeh") else None  # it serves it
    if link and _has_dashboard(info):
        return f"{line}; dashboard: {link}"
    return f"{line}; no dashboard (install bokeh, or set cluster.dashboard_address)"


def _has_dashboard(info: dict) -> bool:
    return "dashboard" in info.get("services", {})


def gpu_workers(client) -> int:
    """Workers that advertise the resource GPU."""
    return task_slots(client)["gpu_workers"]
