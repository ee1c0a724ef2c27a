"""What every stage's tasks share on a worker: the scene and the depth estimator read once per
process, the ``TaskReport`` of a task, and the skip / mark-done / record-failure frame of a
task with one key.

Per worker process, the scene is read once and the depth estimator built once (module-level
caches keyed by the scene and by the model config plus the checkpoint's fingerprint). A worker
may run several tasks at once (threads_per_worker), so the caches take a lock.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import resource
import socket
import threading
import time

from pipeline.disk import is_disk_error
from pipeline.fingerprint import config_fingerprint, scene_fingerprint
from pipeline.stages.records import RunContext, TaskReport

log = logging.getLogger("pipeline.stages")

_SCENES: dict = {}
_ESTIMATORS: dict = {}
_MODEL_LOADS = 0
_CACHE_LOCK = threading.Lock()


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def peak_rss_mb() -> float:
    """Peak resident memory of this process's own address space, MiB.

    Linux: ``VmHWM`` of /proc/self/status. Not ``ru_maxrss``: that survives ``execve``, so a
    worker spawned by a large driver process reports the driver's peak, not its own.
    """
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux, else bytes


def task_report(stage: str, key: str, started: float, clock: float, **fields) -> TaskReport:
    """The ``TaskReport`` of a task that began at ``started`` (epoch s) / ``clock`` (perf
    counter), with this worker's name, peak memory and model loads."""
    return TaskReport(stage=stage, key=key, seconds=time.perf_counter() - clock, started=started,
                      worker=_worker_name(), peak_rss_mb=peak_rss_mb(),
                      model_loads=_MODEL_LOADS, **fields)


def worker_scene(ctx: RunContext):
    """The run's ``Scene``, read once per process; RuntimeError when it changed on disk."""
    from pipeline.scene.readers import read_run_scene

    section = ctx.config.scene
    key = (ctx.scene_path, ctx.work_dir, section, ctx.scene_fingerprint)
    with _CACHE_LOCK:
        if key not in _SCENES:
            scene = read_run_scene(ctx.scene_path, section, work_dir=ctx.work_dir)
            if scene_fingerprint(scene) != ctx.scene_fingerprint:
                raise RuntimeError(f"scene {ctx.scene_path} changed on disk since the run started "
                                   "(its cameras, sizes or pairs differ); start the run again")
            _SCENES.clear()
            _SCENES[key] = scene
        return _SCENES[key]


def worker_estimator(ctx: RunContext):
    """The ``DepthInferencer`` of the run's model config and checkpoint, built once per process.

    Its torch threads are the process's current setting (the worker plugin of
    ``pipeline.runner.cluster`` sets them), so building it changes nothing else.
    """
    global _MODEL_LOADS
    import torch

    from pipeline.inference import DepthInferencer

    model = ctx.config.model
    key = (config_fingerprint(dataclasses.replace(model, torch_threads=0)),
           ctx.checkpoint_fingerprint)
    with _CACHE_LOCK:
        if key not in _ESTIMATORS:
            _ESTIMATORS.clear()
            _ESTIMATORS[key] = DepthInferencer(dataclasses.replace(
                model, torch_threads=model.torch_threads or torch.get_num_threads()))
            _MODEL_LOADS += 1
        return _ESTIMATORS[key]


def run_keyed(stage: str, key: str, ctx: RunContext, work) -> TaskReport:
    """Skip ``key`` when done, else run ``work(store) -> info`` (a dict for the done marker)
    and mark it done; per-key errors are recorded (disk errors stop the run)."""
    started, clock = time.time(), time.perf_counter()
    store = ctx.store()
    if store.is_done(stage, key):
        return task_report(stage, f"{stage}-{key}", started, clock, skipped=(key,))
    try:
        info = work(store)
        store.mark_done(stage, key, info)
    except Exception as exc:
        if is_disk_error(exc):
            raise
        log.warning("%s of %s failed: %s", stage, key, exc)
        store.mark_failed(stage, key, exc)
        return task_report(stage, f"{stage}-{key}", started, clock, failed=(key,))
    return task_report(stage, f"{stage}-{key}", started, clock, computed=(key,))
