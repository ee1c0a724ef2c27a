"""Faults during ``d2hc run`` on a LocalCluster of 2 worker processes: a worker process killed
mid-task, an unreadable image, and adaptive scaling; outputs equal the undisturbed run's."""

from __future__ import annotations

import os
import shutil
import sys
import threading
import time

import cloudpickle
import pytest
import numpy as np
from distributed import Client, LocalCluster
from distributed.diagnostics.plugin import WorkerPlugin

from pipeline.cli import main
from pipeline.runner import run_pipeline
from pipeline.store import RunStore
from pipeline.stages.registry import REGISTRY
from run_helpers import run_args, run_config, store_arrays

cloudpickle.register_pickle_by_value(sys.modules[__name__])   # workers cannot import tests


class KillWorkerOnce(WorkerPlugin):
    """Ends the worker process that runs the first task whose key starts with ``prefix``, as
    soon as the file ``trigger`` exists (the done marker of the task's first view: the task is
    then half done). ``flag``, created exclusively, makes it happen once across all workers."""

    name = "test-kill-worker-once"

    def __init__(self, prefix: str, trigger: str, flag: str):
        self.prefix, self.trigger, self.flag = prefix, trigger, flag

    def transition(self, key, start, finish, **kwargs):
        if finish != "executing" or not str(key).startswith(self.prefix):
            return
        try:
            os.close(os.open(self.flag, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
        threading.Thread(target=self._exit_when_triggered, daemon=True).start()

    def _exit_when_triggered(self):
        deadline = time.monotonic() + 60
        while not os.path.exists(self.trigger) and time.monotonic() < deadline:
            time.sleep(0.001)
        os._exit(1)


def _assert_same_outputs(out, reference) -> None:
    expected, got = store_arrays(reference), store_arrays(out)
    for name in expected:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
    assert (out / "merged.ply").read_bytes() == (reference / "merged.ply").read_bytes()


def test_worker_killed_mid_infer_leaves_outputs_identical(run_scene, reference_run, tmp_path):
    out, flag = tmp_path / "out", tmp_path / "killed"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        # the task inferring views 2 and 3 dies once view 2 is done, while it infers view 3
        client.register_plugin(KillWorkerOnce("infer-000002-", str(out / "done/infer/000002.json"),
                                              str(flag)))
        summary = run_pipeline(run_scene[0], out, run_config(), client=client)
    assert flag.exists(), "no worker was killed"
    assert summary.complete
    # Dask ran the task again on a live worker, which kept view 2 and inferred view 3
    retried = [r for r in summary.reports if r.key == "infer-2"]
    assert len(retried) == 1 and retried[0].skipped == (2,) and retried[0].computed == (3,)
    _assert_same_outputs(out, reference_run[0])


@pytest.mark.slow   # the mid-infer kill above drills Dask's retry in the default suite
def test_worker_killed_mid_ortho_leaves_the_rasters_identical(run_scene, reference_run,
                                                              tmp_path):
    from pipeline.io.geotiff import read_raster

    out, flag = tmp_path / "out", tmp_path / "killed"
    shutil.copytree(reference_run[0], out)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        # the orthophoto's tile task dies as it starts, after the scene's gains are written
        client.register_plugin(KillWorkerOnce("ortho-t_", str(out / "done/ortho/gains.json"),
                                              str(flag)))
        summary = run_pipeline(run_scene[0], out, run_config(), restart_from="dsm",
                               client=client)
    assert flag.exists(), "no worker was killed"
    assert summary.complete
    for name in ("dsm.tif", "ortho.tif"):
        np.testing.assert_array_equal(read_raster(out / name)[0],
                                      read_raster(reference_run[0] / name)[0], err_msg=name)


def test_unreadable_image_is_recorded_and_the_rest_completes(run_scene, reference_run, tmp_path,
                                                             capsys):
    scene = tmp_path / "scene"
    shutil.copytree(run_scene[0], scene)
    image = scene / "blended_images" / "00000005.jpg"
    good = image.read_bytes()
    image.write_bytes(good[:good.index(b"\xff\xda")])   # header intact, no pixel data
    out = tmp_path / "out"

    assert main(["run", str(scene), str(out), *run_args()]) == 3   # incomplete
    text = capsys.readouterr().out
    assert "INCOMPLETE" in text
    # view 5 fails, and so do the views that use it as one of their source images
    from pipeline.scene.readers import read_scene

    scene_views = read_scene(scene)
    config = run_config()
    broken = {v for v in range(8)
              if v == 5 or 5 in scene_views.neighbor_indices(v, config.model.num_source_views)}
    assert 1 < len(broken) < 8
    store = RunStore.open(out, REGISTRY)
    failures = {(f.stage, f.key): f for f in store.failures()}
    assert set(failures) == {(stage, v) for stage in ("infer", "filter") for v in broken}
    for v in broken:
        assert "00000005.jpg: the image is truncated or corrupt" in failures[("infer", v)].error
        assert failures[("infer", v)].label == f"{v:08d}"
    assert store.done_keys("infer") == sorted(set(range(8)) - broken)
    assert store.is_done("merge", "run") and (out / "merged.ply").stat().st_size > 1000

    assert main(["status", str(out)]) == 3
    status = capsys.readouterr().out
    assert "infer 00000005: ValueError" in status and "truncated or corrupt" in status

    image.write_bytes(good)   # fixed: the rerun retries the view and completes (in this process)
    assert main(["run", str(scene), str(out), *run_args("cluster.scheduler_address=synchronous")]) == 0
    assert store.failures() == []
    _assert_same_outputs(out, reference_run[0])


def test_run_on_an_existing_adaptive_cluster(run_scene, reference_run, tmp_path):
    """``--scheduler ADDRESS``: the workers of a cluster started elsewhere do the work; that
    cluster is adaptive (1 to 2 workers), so workers may join and leave during the run."""
    out = tmp_path / "out"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        cluster.adapt(minimum=1, maximum=2, interval="200ms", wait_count=2)
        status = main(["run", str(run_scene[0]), str(out), "--no-progress",
                       "--scheduler", cluster.scheduler_address, *run_args()])
        plugins = client.run(lambda dask_worker: sorted(dask_worker.plugins))
    assert status == 0
    assert all("d2hc-worker-setup" in names for names in plugins.values())
    _assert_same_outputs(out, reference_run[0])
