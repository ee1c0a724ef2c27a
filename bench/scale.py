"""Benchmark ``d2hc run`` as the scene grows: orchestration overhead, fuse memory, 1 vs 2 workers.

For each scene size N (synthetic surveys, cached in ``--cache``), in one invocation:

1. A full run on a LocalCluster of ``--workers`` worker processes. Orchestration overhead of
   a phase = wall time / (the largest sum of task seconds of one worker) - 1: the time the
   busiest worker spent outside task bodies (scheduling, (de)serialisation, waiting for
   dependencies, the tail of the phase). Reported for the view phase (infer + filter), the
   fuse phase and the whole run (sum over its phases). Utilisation = sum of all task seconds
   / (task slots x wall).
2. ``--restart-from fuse`` on fresh workers: peak resident memory of the worker processes
   while they only verify the store, fuse and merge (VmHWM of each worker's own address
   space; it includes the ~0.3 GB of imported libraries; the peak after verifying, before the
   first fuse task, is shown too). Not ``ru_maxrss``: a spawned worker inherits its parent's,
   so it would report this driver's peak.
   The tile size is fixed by ``--points-per-tile``, so this stays flat as N grows.
3. ``--restart-from filter`` with 1 worker, then with ``--workers``: wall time of the filter
   and the fuse phases, and the speed-up ratio.

Prints one table per size and the ratios between sizes (memory of the largest size against
200 views, or the smallest size run). Timings on a shared machine are noisy: compare ratios
from one invocation.

Usage: python bench/scale.py --views 100 200 [--size 128x96] [--depths 48] [--workers 2]
       [--cache DIR] [--work DIR] [--points-per-tile 50000]
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from collections import defaultdict
from pathlib import Path

from pipeline.commands.synth import parse_size
from pipeline.config import load_run_config
from pipeline.runner import run_pipeline
from pipeline.synth import synthesize_scene


def cached_scene(cache: Path, views: int, size: tuple[int, int], seed: int) -> Path:
    """The survey of ``views`` views in ``cache`` (synthesized on first use)."""
    folder = cache / f"survey_{views}_{size[0]}x{size[1]}_s{seed}"
    meta = folder / "synth_meta.json"
    if meta.is_file() and json.loads(meta.read_text()).get("num_views") == views:
        return folder
    clock = time.perf_counter()
    synthesize_scene(folder, views, size=size, seed=seed)
    print(f"  synthesized {views} views in {time.perf_counter() - clock:.0f} s -> {folder}")
    return folder


def phase_figures(summary, stages: tuple[str, ...], slots: int) -> dict:
    """Overhead and utilisation of the phase made of ``stages`` (see the module docstring)."""
    reports = [r for r in summary.reports if r.stage in stages]
    wall = max(s.wall_s for s in summary.stages if s.stage in stages)
    per_worker = defaultdict(float)
    for r in reports:
        per_worker[r.worker] += r.seconds
    busiest = max(per_worker.values(), default=0.0)
    total = sum(per_worker.values())
    return {"wall_s": wall, "task_s": total, "busiest_worker_task_s": busiest,
            "overhead": wall / busiest - 1 if busiest else float("nan"),
            "utilisation": total / (slots * wall) if wall else float("nan"), "tasks": len(reports)}


def run_size(views: int, args, work: Path) -> dict:
    scene = cached_scene(args.cache, views, args.size, args.seed)
    out = work / f"run_{views}"
    shutil.rmtree(out, ignore_errors=True)
    settings = ["model.estimator=planesweep", f"model.depth.num_depths={args.depths}",
                "model.torch_threads=1", "cluster.dashboard_address=null",
                f"cluster.n_workers={args.workers}", "cluster.threads_per_worker=1",
                f"cluster.infer_views_per_task={args.infer_batch}",
                f"cluster.filter_views_per_task={args.filter_batch}",
                f"tile.target_points_per_tile={args.points_per_tile}"]
    config = load_run_config(None, settings)
    clock = time.perf_counter()
    full = run_pipeline(scene, out, config)
    total_wall = time.perf_counter() - clock
    assert full.complete, f"run of {views} views incomplete: {full.failures[:3]}"
    slots = args.workers
    view_phase = phase_figures(full, ("infer", "filter"), slots)
    fuse_phase = phase_figures(full, ("fuse",), slots)
    phases = [view_phase, fuse_phase, phase_figures(full, ("tile",), slots),
              phase_figures(full, ("merge",), slots)]
    run_wall = sum(p["wall_s"] for p in phases)
    run_busy = sum(p["busiest_worker_task_s"] for p in phases)

    # 2. fuse memory on fresh workers that do nothing else
    refuse = run_pipeline(scene, out, config, restart_from="fuse")
    fuse_rss = max(r.peak_rss_mb for r in refuse.reports if r.stage == "fuse")
    before_fuse = max((r.peak_rss_mb for r in refuse.reports if r.stage.startswith("verify")),
                      default=float("nan"))   # the same workers, before their first fuse task

    # 3. filter and fuse throughput, 1 worker against args.workers
    walls = {}
    for n in (1, args.workers):
        one = load_run_config(None, settings + [f"cluster.n_workers={n}"])
        again = run_pipeline(scene, out, one, restart_from="filter")
        walls[n] = {s.stage: s.wall_s for s in again.stages}
    return {
        "views": views, "points": full.num_points, "tiles": full.num_tiles,
        "run_wall_s": total_wall, "phases_wall_s": run_wall,
        "run_overhead": run_wall / run_busy - 1 if run_busy else float("nan"),
        "view_phase": view_phase, "fuse_phase": fuse_phase, "fuse_peak_rss_mb": fuse_rss,
        "rss_before_fuse_mb": before_fuse,
        "filter_speedup": walls[1]["filter"] / walls[args.workers]["filter"],
        "fuse_speedup": walls[1]["fuse"] / walls[args.workers]["fuse"],
        "walls_by_workers": walls,
    }


def print_result(r: dict, workers: int) -> None:
    v, f = r["view_phase"], r["fuse_phase"]
    print(f"{r['views']} views: {r['points']:,} points in {r['tiles']} tiles, run {r['run_wall_s']:.1f} s "
          f"(phases {r['phases_wall_s']:.1f} s)")
    print(f"  orchestration overhead: whole run {100 * r['run_overhead']:.1f}%, infer+filter "
          f"{100 * v['overhead']:.1f}% ({v['tasks']} tasks, wall {v['wall_s']:.1f} s, busiest worker "
          f"{v['busiest_worker_task_s']:.1f} s in tasks, utilisation {100 * v['utilisation']:.0f}%), "
          f"fuse {100 * f['overhead']:.1f}% ({f['tasks']} tasks, utilisation "
          f"{100 * f['utilisation']:.0f}%)")
    print(f"  fuse worker peak RSS: {r['fuse_peak_rss_mb']:.0f} MiB (the same workers before "
          f"fusing: {r['rss_before_fuse_mb']:.0f} MiB)")
    print(f"  {workers} workers vs 1: filter x{r['filter_speedup']:.2f}, fuse x{r['fuse_speedup']:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[200, 1000])
    parser.add_argument("--size", type=parse_size, default=(128, 96))
    parser.add_argument("--depths", type=int, default=48)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--infer-batch", type=int, default=1, help="views per infer task")
    parser.add_argument("--filter-batch", type=int, default=8, help="views per filter task")
    parser.add_argument("--points-per-tile", type=int, default=50_000)
    parser.add_argument("--cache", type=Path, default=Path("data/bench_scale"),
                        help="where the synthetic surveys are kept between runs")
    parser.add_argument("--work", type=Path, default=Path("out/bench_scale"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="  %(name)s: %(message)s")
    args.work.mkdir(parents=True, exist_ok=True)
    results = []
    for views in sorted(args.views):
        results.append(run_size(views, args, args.work))
        print_result(results[-1], args.workers)
    if len(results) > 1:
        top = results[-1]
        base = next((r for r in results[:-1] if r["views"] == 200), results[0])
        print(f"fuse peak RSS, {top['views']} views vs {base['views']}: "
              f"x{top['fuse_peak_rss_mb'] / base['fuse_peak_rss_mb']:.2f} (target <= 1.2)")
    worst = max(r["view_phase"]["overhead"] for r in results)
    print(f"largest infer+filter orchestration overhead: {100 * worst:.1f}% (target <= 5%)")
    (args.work / "scale_results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
