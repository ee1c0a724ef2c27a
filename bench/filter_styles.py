"""Filter quality per survey style: P / R / F of the fused cloud for the filter variants on
surveys of each ``d2hc synth`` style (configs/synth_styles), network depth beside true depth.

Run: ``.venv/bin/python bench/filter_styles.py [--styles photographic ...] [--seeds 7100 7101]
[--views 12] [--size 384x288] [--variants default paper fixed adaptive] [--variant NAME=K=V,...]
[--restarts] [--reuse]
[--work /tmp/d2hc_filter_styles] [--set KEY=VALUE ...] [--json OUT.json]``

Per style and seed (7100+: never training's 1000+, validation's 9000+, the accuracy bench's
5000+ or the sweep's 6000+) a survey is synthesized and reconstructed once with the product's
default settings and the shipped weights (``run_pipeline``, synchronous scheduler; ``--set``
applies to it and to every variant): the ``default (network, pipeline)`` row scores its merged
cloud. Then every variant filters the same depth maps in-process as the filter stage does
(``filtered_cloud``: each view against its neighbours, masked by probability, lambda and the
step map per view, kept pixels back-projected: the cloud the merge stage writes, with no voxel
averaging; the default row both ways shows they agree), on the network's depth and on the
scene's true depth (probability 1 where there is a surface): what perfect depth maps reach with
that filter on these views. ``--restarts`` also redoes the run from the filter stage
(``restart_from="filter"``) for each other variant and scores its merged cloud (about a minute
each on 2 shared cores at 12 views). Scored: the cloud against the generator's ground-truth
points at tau = 1 and 2.5 ground sample distances (precision, recall, F). Printed: one table
per style (mean over seeds), the CPU's flags, and which styles tune settings and which are held
out (``roles.yaml``).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from fusion.backproject import backproject
from fusion.consistency import filter_depth
from fusion.metrics import cloud_metrics
from machine import cpu_flags
from pipeline.config import RunConfig, load_run_config
from pipeline.image_io import read_depth_gt
from pipeline.io.ply import read_ply
from pipeline.runner import run_pipeline
from pipeline.scene.readers import read_scene
from pipeline.stages.filter import view_filter_config, view_rel_step
from pipeline.stages.registry import REGISTRY
from pipeline.store import RunStore
from pipeline.synth import synthesize_scene
from pipeline.synth.config import load_style, style_roles

BASE = ["cluster.scheduler_address=synchronous"]
VARIANTS = {
    "default": [],
    "paper": ["filter.check=dynamic", "filter.dynamic_depth_steps=null",
              "filter.dynamic_lambda=200", "filter.dynamic_tau=1.8",
              "filter.dynamic_tau_scaling=none"],
    "fixed": ["filter.check=fixed"],
    "adaptive": ["filter.check=adaptive"],
}


def score(scene_dir: Path, merged: Path) -> dict[str, float]:
    """P, R, F at 1 and 2.5 GSD of the cloud ``merged`` against the scene's true points."""
    gsd = json.loads((scene_dir / "synth_meta.json").read_text())["gsd_m"]
    found = cloud_metrics(read_ply(merged).points, read_ply(scene_dir / "gt_points.ply").points,
                          [gsd, 2.5 * gsd])
    out = {}
    for key, at in zip(("1", "2.5"), found["per_tau"]):
        out.update({f"p{key}": at["precision"], f"r{key}": at["recall"], f"f{key}": at["f_score"]})
    return out


def filtered_cloud(scene, depths: np.ndarray, probs: np.ndarray, config: RunConfig) -> np.ndarray:
    """(P, 3) world points of every view's kept pixels under ``config.filter``, as the filter
    stage keeps them (``pipeline.stages.filter``); ``depths``, ``probs`` (V, H, W)."""
    ctx, cfg, points = SimpleNamespace(config=config), config.filter, []
    for v, view in enumerate(scene.views):
        usable = scene.neighbor_indices(v, cfg.num_neighbors)
        src = depths[usable]
        if cfg.mask_sources_by_prob:
            src = np.where(probs[usable] >= cfg.prob_thresh, src, 0.0).astype(np.float32)
        depth = torch.from_numpy(depths[v])
        result = filter_depth(depth, torch.from_numpy(probs[v]), view.K, view.cam_from_world,
                              torch.from_numpy(src), np.stack([scene.views[j].K for j in usable]),
                              np.stack([scene.views[j].cam_from_world for j in usable]),
                              view_filter_config(ctx, scene, v, depth),
                              view_rel_step(ctx, scene, v, depth))
        points.append(backproject(result.fused_depth, result.mask, view.K,
                                  view.cam_from_world)[0].numpy())
    return np.concatenate(points)


def cloud_score(points: np.ndarray, gt: np.ndarray, gsd: float) -> dict[str, float]:
    """P, R, F at 1 and 2.5 GSD of (P, 3) ``points`` against the true points."""
    out = {}
    for key, at in zip(("1", "2.5"), cloud_metrics(points, gt, [gsd, 2.5 * gsd])["per_tau"]):
        out.update({f"p{key}": at["precision"], f"r{key}": at["recall"], f"f{key}": at["f_score"]})
    return out


def depth_maps(scene, run_dir: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """(V, H, W) depth and probability: the run's store, or the scene's true depth (None)."""
    if run_dir is None:
        depths = np.stack([read_depth_gt(view) for view in scene.views]).astype(np.float32)
        return depths, (depths > 0).astype(np.float32)
    store = RunStore.open(run_dir, REGISTRY)
    return (np.stack([store.read("depth", v) for v in range(len(scene))]),
            np.stack([store.read("prob", v) for v in range(len(scene))]))


def run_style(style: str, seed: int, args, variants: dict[str, list[str]]) -> dict[str, dict]:
    """Scores of every variant (network and true depth) on one survey."""
    size = tuple(int(v) for v in args.size.lower().split("x"))
    scene_dir = args.work / f"{style}_{seed}_{args.views}v_{size[0]}x{size[1]}"
    if not (scene_dir / "synth_meta.json").is_file():
        synthesize_scene(scene_dir, args.views, size=size, seed=seed, config=load_style(style))
    run_dir = args.work / f"run_{scene_dir.name}_network"
    clock = time.perf_counter()
    merged = run_dir / "merged.ply"
    if not (args.reuse and merged.is_file()):
        merged = run_pipeline(scene_dir, run_dir, load_run_config(None, BASE + args.set),
                              restart_from="filter" if (run_dir / "store.zarr").exists()
                              else None).merged
    found = {"default (network, pipeline)": score(scene_dir, merged)}
    print(f"{style} {seed}: run in {time.perf_counter() - clock:.0f} s", flush=True)
    scene = read_scene(scene_dir)
    gsd = json.loads((scene_dir / "synth_meta.json").read_text())["gsd_m"]
    gt = read_ply(scene_dir / "gt_points.ply").points
    for label, source in (("network", run_dir), ("true depth", None)):
        depths, probs = depth_maps(scene, source)
        for name, overrides in variants.items():
            config = load_run_config(None, BASE + args.set + overrides)
            found[f"{name} ({label})"] = cloud_score(filtered_cloud(scene, depths, probs, config),
                                                     gt, gsd)
    for name, overrides in variants.items():
        if args.restarts and name != "default":
            config = load_run_config(None, BASE + args.set + overrides)
            summary = run_pipeline(scene_dir, run_dir, config, restart_from="filter")
            found[f"{name} (network, pipeline)"] = score(scene_dir, summary.merged)
    print(f"{style} {seed}: {json.dumps(found)}", flush=True)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    roles = style_roles()
    parser.add_argument("--styles", nargs="+", default=roles["tuning"] + roles["held_out"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[7100])
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--size", default="384x288")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE,...",
                        help="one more named variant, e.g. 'adaptive 3 steps=filter.check="
                             "adaptive,filter.adaptive_sigma_steps=3'")
    parser.add_argument("--reuse", action="store_true",
                        help="score the run's merged cloud as it is when there is one (it is "
                             "the default filter's unless --restarts ran last)")
    parser.add_argument("--restarts", action="store_true",
                        help="also run each variant through the pipeline (restart from filter)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_filter_styles"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a run-config override for every run (e.g. filter.adaptive_...)")
    parser.add_argument("--json", type=Path, default=None, help="also write the scores here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    variants = {name: VARIANTS[name] for name in args.variants}
    for text in args.variant:
        name, _, overrides = text.partition("=")
        variants[name] = overrides.split(",")
    results = {style: [run_style(style, seed, args, variants) for seed in args.seeds]
               for style in args.styles}
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(f"\nCPU flags: {cpu_flags()}; {args.views} views at {args.size}, seeds {args.seeds}; "
          f"tuning styles {roles['tuning']}, held out {roles['held_out']}")
    for style, per_seed in results.items():
        role = "tuning" if style in roles["tuning"] else "held out"
        print(f"\n{style} ({role})\n| filter | P@1 | R@1 | F@1 | P@2.5 | R@2.5 | F@2.5 |")
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for row in per_seed[0]:
            m = {k: float(np.mean([s[row][k] for s in per_seed])) for k in per_seed[0][row]}
            print(f"| {row} | {m['p1']:.3f} | {m['r1']:.3f} | {m['f1']:.3f} | {m['p2.5']:.3f} | "
                  f"{m['r2.5']:.3f} | {m['f2.5']:.3f} |")


if __name__ == "__main__":
    main()
