"""Calibrating the consistency filter for aerial blocks: F-scores of filter settings on held-out
synthetic surveys, with the same network depth maps for every setting.

Run: ``.venv/bin/python bench/filter_sweep.py [--seeds 6000 6001 6002 6003] [--views 12]
[--size 384x288] [--steps 0.5 1 2 3 4 6] [--taus 0.3 0.45 0.6 0.9 1.2 1.8]
[--work /tmp/d2hc_filter_sweep]
[--set KEY=VALUE ...]``

Per seed (never the accuracy bench's 5000/5001, training's 1000+ or validation's 9000+) a
survey is synthesized and reconstructed once with the default model (``run_pipeline``: D=128
in inverse depth, 4 source views); then, for each filter setting, the run is redone from the
filter stage (``restart_from="filter"``) and its merged cloud scored against the ground-truth
points at tau = 1 and 2.5 ground sample distances. Settings: the default, the paper's (lambda
200, tau 1.8), the paper's with ``in_frame`` scaling, the fixed check (1 px, 1%, 3 views), and
a grid of the dynamic check with lambda from the hypothesis spacing
(``filter.dynamic_depth_steps``) and tau per visible neighbour (``in_frame``); ``--steps`` and
``--taus`` with no values leave the grid out. Printed: F per
seed and the mean, precision and recall of the mean, sorted by mean F @ 1 GSD.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from fusion.metrics import cloud_metrics
from pipeline.config import load_run_config
from pipeline.io.ply import read_ply
from pipeline.runner import run_pipeline
from pipeline.synth import synthesize_scene

BASE = ["model.depth.num_depths=128", "model.depth.spacing=inverse_depth",
        "model.num_source_views=4", "cluster.scheduler_address=synchronous"]


def settings(steps: list[float], taus: list[float]) -> dict[str, list[str]]:
    """Named filter settings: the presets, then the calibrated grid."""
    paper = ["filter.dynamic_depth_steps=null", "filter.dynamic_tau=1.8"]
    named = {"default (steps 4, tau 0.45 in_frame)": [],
             "paper (lambda 200, tau 1.8)": paper + ["filter.dynamic_tau_scaling=none"],
             "paper + in_frame": paper + ["filter.dynamic_tau_scaling=in_frame"],
             "fixed (1 px, 1%, 3 views)": ["filter.check=fixed"]}
    for s in steps:
        for t in taus:
            named[f"steps {s:g}, tau {t:g} in_frame"] = [
                f"filter.dynamic_depth_steps={s}", f"filter.dynamic_tau={t}",
                "filter.dynamic_tau_scaling=in_frame"]
    return named


def score(scene_dir: Path, merged: Path) -> dict[str, float]:
    gsd = json.loads((scene_dir / "synth_meta.json").read_text())["gsd_m"]
    found = cloud_metrics(read_ply(merged).points, read_ply(scene_dir / "gt_points.ply").points,
                          [gsd, 2.5 * gsd])
    one, wide = found["per_tau"]
    return {"f1": one["f_score"], "p1": one["precision"], "r1": one["recall"],
            "f25": wide["f_score"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[6000, 6001, 6002, 6003])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--size", default="384x288")
    parser.add_argument("--steps", type=float, nargs="*", default=[0.5, 1, 2, 3, 4, 6])
    parser.add_argument("--taus", type=float, nargs="*", default=[0.3, 0.45, 0.6, 0.9, 1.2, 1.8])
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_filter_sweep"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a run-config override for every run (e.g. model.checkpoint=...)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    named = settings(args.steps, args.taus)
    results: dict[str, dict[int, dict]] = {name: {} for name in named}
    for seed in args.seeds:
        scene_dir = args.work / f"scene_{seed}_{args.views}v_{size[0]}x{size[1]}"
        if not (scene_dir / "synth_meta.json").is_file():
            synthesize_scene(scene_dir, args.views, size=size, seed=seed)
        run_dir = args.work / f"run_{seed}"
        clock = time.perf_counter()
        run_pipeline(scene_dir, run_dir, load_run_config(None, BASE + args.set),   # infer once
                     restart_from="filter" if run_dir.exists() else None)
        print(f"seed {seed}: depth maps in {time.perf_counter() - clock:.0f} s", flush=True)
        for name, overrides in named.items():
            config = load_run_config(None, BASE + args.set + overrides)
            summary = run_pipeline(scene_dir, run_dir, config, restart_from="filter")
            results[name][seed] = score(scene_dir, summary.merged)
        best = max(named, key=lambda n: results[n][seed]["f1"])
        print(f"seed {seed}: best {best} F@1GSD {results[best][seed]['f1']:.3f}", flush=True)

    def mean(name, key):
        return float(np.mean([results[name][s][key] for s in args.seeds]))

    order = sorted(named, key=lambda n: -mean(n, "f1"))
    seeds = " | ".join(str(s) for s in args.seeds)
    print(f"\n| filter | F@1GSD {seeds} | mean F@1GSD | P | R | mean F@2.5GSD |")
    print("| --- | " + " | ".join("---" for _ in args.seeds) + " | --- | --- | --- | --- |")
    for name in order:
        per_seed = " | ".join(f"{results[name][s]['f1']:.3f}" for s in args.seeds)
        print(f"| {name} | {per_seed} | {mean(name, 'f1'):.3f} | {mean(name, 'p1'):.3f} | "
              f"{mean(name, 'r1'):.3f} | {mean(name, 'f25'):.3f} |")
    print(f"\nbest: {order[0]} ({' '.join('--set ' + o for o in named[order[0]])})")


if __name__ == "__main__":
    main()
