"""Accuracy of the shipped model against the plane-sweep baseline on held-out synthetic scenes.

Run: ``.venv/bin/python bench/accuracy.py [--seeds 5000 5001] [--views 12] [--size 384x288]
[--checkpoint model/weights/d2hc_aerial.pt] [--work /tmp/d2hc_accuracy] [--set KEY=VALUE ...]
[--estimators planesweep network groundtruth]``

Both estimators run through the product's own pipeline (``run_pipeline``: infer, dynamic
filter, tiles, fusion, merge) at the issue's test setting: D=128 in inverse depth, 4 source
views, images 384x288 or larger, scene seeds never used in training (training uses 1000+,
validation 9000+). Printed side by side, per scene and pooled:
- before filtering, the share of valid pixels within 1% relative depth error (and 0.5%, 2%);
- after dynamic filtering and fusion, the F-score at tau = 1 ground sample distance;
- the DSM against the ground-truth cloud rasterised on its grid (RMSE, median error, share of
  cells within 1 GSD, completeness) and the orthophoto against the generator's true one (mean
  absolute colour error, SSIM, coverage).
The ``groundtruth`` row feeds the scene's ground-truth depth (probability 1) through the same
filter and fusion: the F-score that perfect depth maps reach on these views, the ceiling for
both estimators (the rest of the ground-truth cloud is seen by too few views to pass the check).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

import numpy as np

from fusion.metrics import cloud_metrics, depth_metrics
from pipeline.config import load_run_config
from pipeline.image_io import read_depth_gt
from pipeline.io.ply import read_ply
from pipeline.product_eval import evaluate_dsm, evaluate_ortho
from pipeline.scene.readers import read_scene
from pipeline.runner import run_pipeline
from pipeline.runner.true_depth import seed_true_depth
from pipeline.stages.registry import REGISTRY
from pipeline.store import RunStore
from pipeline.synth import synthesize_scene


def evaluate(scene_dir: Path, run_dir: Path, overrides: list[str], ground_truth: bool = False) -> dict:
    config = load_run_config(None, ["model.depth.num_depths=128", "model.depth.spacing=inverse_depth",
                                    "model.num_source_views=4", "cluster.scheduler_address=synchronous",
                                    *overrides])
    scene = read_scene(scene_dir)
    if ground_truth:
        seed_true_depth(scene, run_dir, config)
    summary = run_pipeline(scene_dir, run_dir, config)
    store = RunStore.open(run_dir, REGISTRY)
    preds, gts = [], []
    for i, view in enumerate(scene.views):
        preds.append(store.read("depth", i).ravel())
        gts.append(read_depth_gt(view).ravel())
    depth = depth_metrics(np.concatenate(preds), np.concatenate(gts))
    gsd = json.loads((scene_dir / "synth_meta.json").read_text())["gsd_m"]
    cloud = cloud_metrics(read_ply(summary.merged).points, read_ply(scene_dir / "gt_points.ply").points,
                          [gsd])
    at_gsd = cloud["per_tau"][0]
    out = {"within_0.25pct": depth["within_0.25pct"],
           "within_0.5pct": depth["within_0.5pct"], "within_1pct": depth["within_1pct"],
           "within_2pct": depth["within_2pct"], "f_1gsd": at_gsd["f_score"],
           "precision_1gsd": at_gsd["precision"], "recall_1gsd": at_gsd["recall"],
           "points": summary.num_points, "seconds": summary.elapsed_s}
    if (run_dir / "dsm.tif").is_file():
        dsm = evaluate_dsm(run_dir / "dsm.tif", scene_dir / "gt_points.ply")
        out.update({f"dsm_{k}": dsm[k] for k in ("cell_m", "rmse_m", "median_abs_m",
                                                 "within_tolerance", "completeness")})
    if (run_dir / "ortho.tif").is_file():
        ortho = evaluate_ortho(run_dir / "ortho.tif", scene_dir, run_dir / "dsm.tif")
        out.update({f"ortho_{k}": ortho[k] for k in ("mae", "ssim", "coverage")})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[5000, 5001])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--size", default="384x288")
    parser.add_argument("--checkpoint", default=None, help="default: the shipped weights")
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_accuracy"))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a run-config override for both estimators (e.g. model.prob_radius=1)")
    parser.add_argument("--estimators", nargs="+", choices=("planesweep", "network", "groundtruth"),
                        default=["planesweep", "network", "groundtruth"])
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    network = ["model.estimator=network"] + ([f"model.checkpoint={args.checkpoint}"] if args.checkpoint else [])
    estimators = {"planesweep": ["model.estimator=planesweep", *args.set],
                  "network": network + args.set,
                  # infer is seeded with ground truth, never run: any estimator's fingerprint does
                  "groundtruth": ["model.estimator=planesweep", *args.set]}
    estimators = {name: estimators[name] for name in args.estimators}
    rows = []
    for seed in args.seeds:
        scene_dir = args.work / f"scene_{seed}_{args.views}v_{size[0]}x{size[1]}"
        if not (scene_dir / "synth_meta.json").is_file():
            synthesize_scene(scene_dir, args.views, size=size, seed=seed)
        for name, overrides in estimators.items():
            run_dir = args.work / f"run_{seed}_{name}"
            shutil.rmtree(run_dir, ignore_errors=True)
            rows.append((seed, name, evaluate(scene_dir, run_dir, overrides, name == "groundtruth")))
            print(seed, name, json.dumps(rows[-1][2]), flush=True)
    print(f"\n{'seed':>6} {'estimator':>12} {'<0.25%':>7} {'<0.5%':>7} {'<1%':>7} {'<2%':>7} "
          f"{'F@1GSD':>7} {'P':>6} {'R':>6} {'s':>6}")
    for seed, name, m in rows:
        print(f"{seed:>6} {name:>12} {m['within_0.25pct']:>7.3f} {m['within_0.5pct']:>7.3f} "
              f"{m['within_1pct']:>7.3f} "
              f"{m['within_2pct']:>7.3f} {m['f_1gsd']:>7.3f} {m['precision_1gsd']:>6.3f} "
              f"{m['recall_1gsd']:>6.3f} {m['seconds']:>6.1f}")
    if any("dsm_rmse_m" in m for _, _, m in rows):
        print(f"\n{'seed':>6} {'estimator':>12} {'cell m':>7} {'DSM RMSE':>9} {'median':>7} "
              f"{'<1 GSD':>7} {'compl.':>7} {'ortho MAE':>10} {'SSIM':>6} {'cover':>6}")
        for seed, name, m in rows:
            print(f"{seed:>6} {name:>12} {m['dsm_cell_m']:>7.2f} {m['dsm_rmse_m']:>9.3f} "
                  f"{m['dsm_median_abs_m']:>7.3f} {m['dsm_within_tolerance']:>7.3f} "
                  f"{m['dsm_completeness']:>7.3f} {m.get('ortho_mae', float('nan')):>10.2f} "
                  f"{m.get('ortho_ssim', float('nan')):>6.3f} "
                  f"{m.get('ortho_coverage', float('nan')):>6.3f}")
    for name in estimators:
        sel = [m for _, n, m in rows if n == name]
        print(f"{'mean':>6} {name:>12} {np.mean([m['within_0.25pct'] for m in sel]):>7.3f} "
              f"{np.mean([m['within_0.5pct'] for m in sel]):>7.3f} "
              f"{np.mean([m['within_1pct'] for m in sel]):>7.3f} {np.mean([m['within_2pct'] for m in sel]):>7.3f} "
              f"{np.mean([m['f_1gsd'] for m in sel]):>7.3f}")
    net = [m for _, n, m in rows if n == "network"]
    ps = [m for _, n, m in rows if n == "planesweep"]
    if not (net and ps):
        return
    d1 = np.mean([m["within_1pct"] for m in net]) - np.mean([m["within_1pct"] for m in ps])
    df = np.mean([m["f_1gsd"] for m in net]) - np.mean([m["f_1gsd"] for m in ps])
    print(f"\nnetwork - planesweep: within 1% {d1:+.3f} (target >= +0.15, network >= 0.75); "
          f"F@1GSD {df:+.3f} (target >= +0.10)")


if __name__ == "__main__":
    main()
