"""Views per hour of the infer stage on this machine: LocalCluster layouts against each other.

Run: ``.venv/bin/python bench/infer_layout.py [--views 12] [--size 384x288] [--depths 128]
[--layouts 1x2 2x1] [--work /tmp/d2hc_layout]``

A synthetic survey (``d2hc synth``, seed 4343) is reconstructed by ``run_pipeline`` on a
LocalCluster once per layout ``WxT`` (W worker processes with T torch threads each, one task
slot per worker), with the default model settings (the fast path: compiled, bf16 where the CPU
has it). Printed per layout: the infer stage's wall time, views per hour from it, the summed
task seconds, and views per hour once warm (the views after each worker's first, from the
per-view seconds in the store): the first view of each worker includes loading the model and
compiling, which a long run pays once. The layouts run one after the other on a fresh run folder.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from pathlib import Path

from pipeline.config import load_run_config
from pipeline.runner import run_pipeline
from pipeline.stages.registry import REGISTRY
from pipeline.store import RunStore
from pipeline.synth import synthesize_scene

SEED = 4343


def run_layout(scene: Path, work: Path, workers: int, threads: int, depths: int) -> dict:
    out = work / f"run_{workers}x{threads}"
    shutil.rmtree(out, ignore_errors=True)
    config = load_run_config(None, [f"cluster.n_workers={workers}", f"model.torch_threads={threads}",
                                    "cluster.threads_per_worker=1", "cluster.dashboard_address=null",
                                    f"model.depth.num_depths={depths}"])
    summary = run_pipeline(scene, out, config)
    infer = next(s for s in summary.stages if s.stage == "infer")
    reports = [r for r in summary.reports if r.stage == "infer"]
    store = RunStore.open(out, REGISTRY)
    first_of_worker, warm = {}, []
    for report in sorted(reports, key=lambda r: r.started):
        for v in report.computed:
            seconds = store.done_record("infer", v)["seconds"]
            if report.worker in first_of_worker:
                warm.append(seconds)
            else:
                first_of_worker[report.worker] = seconds
    warm_rate = workers * 3600 / (sum(warm) / len(warm)) if warm else float("nan")
    return {"layout": f"{workers}x{threads}", "views": infer.computed, "wall_s": infer.wall_s,
            "task_s": infer.task_s, "per_hour": infer.computed * 3600 / infer.wall_s,
            "warm_per_hour": warm_rate, "first_s": max(first_of_worker.values())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--size", default="384x288")
    parser.add_argument("--depths", type=int, default=128)
    parser.add_argument("--layouts", nargs="+", default=["1x2", "2x1"])
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_layout"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    width, height = (int(v) for v in args.size.lower().split("x"))
    scene = args.work / f"survey_{args.views}v_{width}x{height}"
    if not (scene / "synth_meta.json").is_file():
        synthesize_scene(scene, args.views, size=(width, height), seed=SEED)
    rows = []
    for layout in args.layouts:
        workers, threads = (int(v) for v in layout.split("x"))
        rows.append(run_layout(scene, args.work, workers, threads, args.depths))
        print(rows[-1], flush=True)
    print(f"\n{args.views} views at {width}x{height}, D={args.depths}, default model settings")
    print("| layout (workers x torch threads) | infer wall s | views/hour | task s | "
          "first view of a worker s | views/hour warm |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['layout']} | {r['wall_s']:.1f} | {r['per_hour']:.0f} | {r['task_s']:.1f} | "
              f"{r['first_s']:.1f} | {r['warm_per_hour']:.0f} |")


if __name__ == "__main__":
    main()
