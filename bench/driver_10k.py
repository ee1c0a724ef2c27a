"""The driver's share of a run at 1,000 to 10,000 views, without the tasks' compute.

A full ``d2hc run`` of 10,000 views (``bench/scale_10k.py``) takes tens of minutes of task
time; this bench measures the parts of it that are the driver's and the scheduler's, each on a
``bench/grid_survey.py`` survey whose run store is filled directly (every view's infer and
filter chunks and done markers, as if computed):

* prepare: ``prepare_run`` (read the scene, fingerprint it, open the store);
* plan: the infer + filter plan of a fresh store (every view to do) and of a half-done one;
* tile plan: ``make_tile_plan`` (reads every filtered view's bounds, counts and depth);
* verify, all: a resume's read-back of every done view's chunks (``infer`` + ``filter``
  ``verify`` with ``cluster.verify_read_back: all``: the listing, then the tasks, run here one
  after another: divide the tasks' part by the task slots for a cluster);
* verify, recent (the default): the same resume of a run whose markers are an hour old but for
  the last ``RECENT_SHARE`` of its views (a crash's latest work): one listing of every done
  view's chunks, then only those views read back;
* before: the tile plan's reads and the read-back done a view and an array at a time (as
  before ``RunStore.read_views``), timed on ``SAMPLE`` views and scaled to all;
* submit: the fresh store's infer + filter tasks, their work replaced by a no-op, submitted to
  a scheduler process with ``--workers`` workers as ``run_on_dask`` does: seconds to submit,
  and the scheduler's peak RSS once it holds them all (then they are cancelled).

The driver's peak RSS (this process, which also fills the store) is printed last. CPU
seconds and wall seconds; a shared machine makes wall times noisy: compare ratios.

Usage: python bench/driver_10k.py [--views 1000 3000 10000] [--work /tmp/d2hc_driver10k]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from grid_survey import HEIGHT_M, write_grid_survey  # noqa: E402
from machine import cpu_flags  # noqa: E402
from scale_10k import SETTINGS, Cluster, vm_hwm_mb  # noqa: E402

from pipeline.config import load_run_config  # noqa: E402
from pipeline.runner.driver import prepare_run  # noqa: E402
from pipeline.runner.execute import run_in_process  # noqa: E402
from pipeline.stages import filter as filter_stage  # noqa: E402
from pipeline.stages import infer as infer_stage  # noqa: E402
from pipeline.stages.records import PlanContext, TaskReport, run_token  # noqa: E402
from pipeline.stages.tile import make_tile_plan  # noqa: E402


SAMPLE = 500
"""Views the per-view ("before") reads are timed on; scaled to all views."""
RECENT_SHARE = 0.02
"""Share of the views marked within ``cluster.verify_recent_s`` of the last marker in the
"recent" verify: a 10,000-view run at 1 view/s (fast tasks) marks 120 in 120 s."""


def fill_store(store, scene) -> None:
    """Every view's infer and filter arrays (a plane at the survey's height) and done markers."""
    num_views, height, width = store.shape
    depth = np.full((num_views, height, width), HEIGHT_M, np.float32)
    centres = np.stack([v.center_world for v in scene.views])
    bounds = np.concatenate([centres[:, :2] - 50.0, centres[:, :2] + 50.0], axis=1)
    arrays = {"depth": depth, "prob": np.ones_like(depth), "filtered_depth": depth,
              "mask": np.ones(depth.shape, bool), "c_geo": np.ones_like(depth),
              "num_consistent": np.full(depth.shape, 4, np.uint8), "ground_bounds": bounds,
              "num_points": np.full(num_views, height * width, np.int64)}
    for name, value in arrays.items():
        store._array(name)[:] = value      # one write per array (a bench shortcut)
    for stage in ("infer", "filter"):   # the markers mark_done writes, less its atomic rename
        store.mark_done(stage, 0, {"median_depth": HEIGHT_M})
        marker = lambda v: store.location.local_path(store._marker("done", stage, v))  # noqa: E731
        text = marker(0).read_text()
        for v in range(1, num_views):
            marker(v).write_text(text.replace('"key": 0', f'"key": {v}'))


def age_markers(out: Path, views: int) -> None:
    """Every done marker an hour old, but for those of the last ``RECENT_SHARE`` of the views."""
    now = time.time()
    last = views - max(1, int(RECENT_SHARE * views))
    for stage in ("infer", "filter"):
        for path in (out / "done" / stage).iterdir():
            old = now if int(path.stem) >= last else now - 3600
            os.utime(path, (old, old))


def noop(*args):
    """A task that does nothing (what the scheduler sees of a task, less its work)."""
    return TaskReport(stage="noop", key="noop", seconds=0.0, started=time.time(), worker="",
                      peak_rss_mb=0.0, model_loads=0)


def clocked(func):
    """(wall s, CPU s, result) of ``func()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = func()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def plan_views(prepared) -> list:
    run = PlanContext(prepared.store, prepared.scene, prepared.ctx, token=run_token())
    run.batch = infer_stage.plan(run)
    return run.batch + filter_stage.plan(run)


def measure(views: int, work: Path, workers: int) -> dict:
    scene_dir = work / f"grid_{views}"
    if not (scene_dir / "pair.txt").is_file():
        write_grid_survey(scene_dir, views)
    out = work / f"run_{views}"
    shutil.rmtree(out, ignore_errors=True)
    config = load_run_config(None, list(SETTINGS) + ["cluster.scheduler_address=synchronous"])
    row = {"views": views}
    row["prepare_s"], _, prepared = clocked(lambda: prepare_run(scene_dir, out, config))
    row["plan_fresh_s"], _, fresh = clocked(lambda: plan_views(prepared))
    row["tasks"] = len(fresh)
    fill_store(prepared.store, prepared.scene)
    for v in range(0, views, 2):          # half done
        prepared.store.forget("filter", v)
    row["plan_half_s"], _, _ = clocked(lambda: plan_views(prepared))
    for v in range(0, views, 2):
        prepared.store.mark_done("filter", v, {"median_depth": HEIGHT_M})
    row["tile_plan_s"], _, _ = clocked(lambda: make_tile_plan(prepared.ctx, prepared.store))
    for mode in ("all", "recent"):
        if mode == "recent":
            age_markers(out, views)
        # recent: as after a restart of a host whose kernel writes back within 90 s (the
        # default window of cluster.verify_recent_s: auto is 0 where the host did not restart)
        cluster_section = dataclasses.replace(config.cluster, verify_read_back=mode,
                                              verify_recent_s=120.0)
        ctx = dataclasses.replace(prepared.ctx, config=dataclasses.replace(
            prepared.ctx.config, cluster=cluster_section))
        run = PlanContext(prepared.store, prepared.scene, ctx, token=run_token())
        listing, _, verify = clocked(lambda: infer_stage.verify(run) + filter_stage.verify(run))
        wall, cpu, outcomes = clocked(lambda: run_in_process(verify))
        assert all(o.error is None and not o.report.failed for o in outcomes)
        row[f"verify_{mode}_list_s"], row[f"verify_{mode}_read_s"] = listing, wall
        row[f"verify_{mode}_cpu_s"] = cpu
        row[f"verify_{mode}_views"] = sum(len(o.report.computed) for o in outcomes)
    # before: a read per view and array, on the first SAMPLE views, scaled to all of them
    sample = list(range(min(SAMPLE, views)))
    store = prepared.store
    wall, _, _ = clocked(lambda: [store.read(n, v) for n in ("ground_bounds", "num_points")
                                  for v in sample])
    row["per_view_bounds_s"] = wall * views / len(sample)
    wall, cpu, _ = clocked(lambda: [store.is_done(stage, v, verify=True)
                                    for stage in ("infer", "filter") for v in sample])
    row["per_view_verify_s"], row["per_view_verify_cpu_s"] = (wall * views / len(sample),
                                                              cpu * views / len(sample))

    cluster = Cluster(workers, work / "cluster")
    try:
        from distributed import Client

        with Client(cluster.address) as client:
            tasks = [dataclasses.replace(t, func=noop, args=()) for t in fresh]
            futures, clock = {}, time.perf_counter()
            for t in tasks:                 # as run_on_dask submits
                deps = [futures[d] for d in t.deps if d in futures]
                futures[t.key] = client.submit(noop, *deps, key=t.key, pure=False,
                                               priority=t.priority, retries=1)
            row["submit_s"] = time.perf_counter() - clock
            client.run_on_scheduler(lambda: None)   # every submission has arrived
            row["scheduler_rss_mb"] = vm_hwm_mb(cluster.scheduler.pid)
            client.cancel(list(futures.values()))
    finally:
        cluster.kill()
    row["driver_rss_mb"] = vm_hwm_mb(os.getpid())
    shutil.rmtree(out, ignore_errors=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[1000, 3000, 10000])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_driver10k"))
    parser.add_argument("--keep", action="store_true", help="keep the scenes")
    args = parser.parse_args()
    print(f"CPU: {cpu_flags()}; {os.cpu_count()} cores; views 32x24; wall seconds")
    rows = []
    for views in sorted(args.views):
        rows.append(measure(views, args.work, args.workers))
        print(rows[-1], flush=True)
    print("| views | tasks | prepare s | plan (fresh) s | plan (half done) s | tile plan s "
          "(per-view reads) | verify all: list + read s, CPU s (per-view reads) | verify "
          "recent: list + read s (views read) | recent / all | submit s "
          "| scheduler RSS MiB | driver RSS MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        every = r["verify_all_list_s"] + r["verify_all_read_s"]
        recent = r["verify_recent_list_s"] + r["verify_recent_read_s"]
        print(f"| {r['views']} | {r['tasks']} | {r['prepare_s']:.2f} | {r['plan_fresh_s']:.2f} | "
              f"{r['plan_half_s']:.2f} | {r['tile_plan_s']:.2f} ({r['per_view_bounds_s']:.1f}) | "
              f"{r['verify_all_list_s']:.1f} + {r['verify_all_read_s']:.1f}, "
              f"{r['verify_all_cpu_s']:.1f} ({r['per_view_verify_s']:.1f}, "
              f"{r['per_view_verify_cpu_s']:.1f}) | {r['verify_recent_list_s']:.2f} + "
              f"{r['verify_recent_read_s']:.2f} ({r['verify_recent_views']}) | "
              f"{recent / every:.3f} | {r['submit_s']:.2f} | "
              f"{r['scheduler_rss_mb']:.0f} | {r['driver_rss_mb']:.0f} |")
    if not args.keep:
        shutil.rmtree(args.work, ignore_errors=True)


if __name__ == "__main__":
    main()
