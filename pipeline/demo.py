"""``python -m pipeline.demo OUT`` (``make demo``): synthesize a small aerial survey, reconstruct
it end to end on a local Dask cluster (cloud, LAZ, DSM, orthophoto, report), evaluate the
merged cloud, the DSM and the orthophoto against the survey's ground truth, print the run's
summary and the scores, and write them to ``OUT/run/eval.json`` for the report.

Uses DH-RMVSNet with the shipped weights (``model/weights/d2hc_aerial.pt``) when they exist,
otherwise the classical plane sweep (and says so). ``OUT/scene`` holds the survey (reused when
already there with the same settings), ``OUT/run`` the run folder: run the demo again and the
finished run is found complete (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

log = logging.getLogger("d2hc.demo")

TAU_MULTIPLES = (1.0, 2.0, 4.0)   # thresholds in nadir ground sample distances


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m pipeline.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="demo folder (scene/ and run/ inside)")
    parser.add_argument("--views", type=int, default=30, help="views of the survey (default 30)")
    parser.add_argument("--size", default="256x192", metavar="WxH", help="image size (256x192)")
    parser.add_argument("--depths", type=int, default=48, help="depth hypotheses D (default 48)")
    parser.add_argument("--seed", type=int, default=7, help="survey seed (default 7)")
    parser.add_argument("--workers", type=int, default=None, help="LocalCluster workers")
    parser.add_argument("--fresh", action="store_true", help="delete OUT/run first")
    return parser.parse_args(argv)


def _scene(folder: Path, views: int, size: tuple[int, int], seed: int) -> tuple[Path, dict]:
    """The survey in ``folder``, synthesized unless one with these settings is already there."""
    from pipeline.synth import synthesize_scene

    meta_path = folder / "synth_meta.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        if (meta.get("num_views"), tuple(meta.get("image_size", ())), meta.get("seed")) == \
                (views, size, seed):
            log.info("reusing the survey in %s", folder)
            return folder, meta
    log.info("synthesizing %d views of %dx%d px (seed %d) into %s", views, *size, seed, folder)
    synthesize_scene(folder, views, size=size, seed=seed)
    return folder, json.loads(meta_path.read_text())


def demo_overrides(depths: int, workers: int | None) -> list[str]:
    """The demo's config: the network when shipped weights exist, else the plane sweep."""
    from pipeline.checkpoints import DEFAULT_WEIGHTS

    overrides = [f"model.depth.num_depths={depths}", "cluster.dashboard_address=':0'"]
    if DEFAULT_WEIGHTS.is_file():
        log.info("depth estimator: DH-RMVSNet with the shipped weights %s", DEFAULT_WEIGHTS)
        overrides.append("model.estimator=network")
    else:
        log.warning("no shipped weights at %s yet: the demo uses the classical plane sweep "
                    "(model.estimator=planesweep) instead of the network", DEFAULT_WEIGHTS)
        overrides.append("model.estimator=planesweep")
    if workers:
        overrides.append(f"cluster.n_workers={workers}")
    return overrides


def main(argv: list[str] | None = None) -> int:
    from fusion.metrics import cloud_metrics
    from pipeline.commands.run import format_summary
    from pipeline.config import load_run_config
    from pipeline.io.atomic import write_text_atomic
    from pipeline.io.ply import read_ply
    from pipeline.product_eval import evaluate_dsm, evaluate_ortho
    from pipeline.report import write_report
    from pipeline.runner import run_pipeline
    from pipeline.stages.registry import REGISTRY
    from pipeline.store import IncompatibleStoreError

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    args = parse_args(argv)
    width, height = (int(x) for x in args.size.lower().split("x"))
    scene, meta = _scene(args.out / "scene", args.views, (width, height), args.seed)
    run_dir = args.out / "run"
    if args.fresh:
        shutil.rmtree(run_dir, ignore_errors=True)
    config = load_run_config(None, demo_overrides(args.depths, args.workers))
    try:
        summary = run_pipeline(scene, run_dir, config, progress=sys.stderr.isatty())
    except IncompatibleStoreError:   # an earlier demo, with other weights or settings
        log.info("%s was made by an earlier demo with other weights or settings: redoing it",
                 run_dir)
        summary = run_pipeline(scene, run_dir, config, restart_from="infer",
                               progress=sys.stderr.isatty())
    print(format_summary(summary))
    if summary.merged is None or summary.num_points == 0:
        print("demo: no merged cloud to evaluate")
        return summary.exit_status or 1
    taus = [m * meta["gsd_m"] for m in TAU_MULTIPLES]
    metrics = cloud_metrics(read_ply(summary.merged).points,
                            read_ply(scene / "gt_points.ply").points, taus)
    print(f"evaluation against {scene / 'gt_points.ply'} (GSD {meta['gsd_m']:.3f} m):")
    for m, row in zip(TAU_MULTIPLES, metrics["per_tau"]):
        print(f"  tau = {m:g} GSD ({row['tau']:.3f} m): precision {row['precision']:.3f}, "
              f"recall {row['recall']:.3f}, F-score {row['f_score']:.3f}")
    print(f"  mean distance: accuracy {metrics['accuracy_mean']:.3f} m, "
          f"completeness {metrics['completeness_mean']:.3f} m")
    write_text_atomic(run_dir / "demo_metrics.json", json.dumps(metrics, indent=1))
    quality = {"cloud": metrics}
    if (run_dir / "dsm.tif").is_file():
        dsm = quality["dsm"] = evaluate_dsm(run_dir / "dsm.tif", scene / "gt_points.ply")
        print(f"  DSM ({dsm['cell_m']:g} m cells) against the truth rasterised on its grid: RMSE "
              f"{dsm['rmse_m']:.3f} m, median |error| {dsm['median_abs_m']:.3f} m, "
              f"{dsm['within_tolerance']:.1%} of cells within 1 GSD, completeness "
              f"{dsm['completeness']:.1%}")
    if (run_dir / "ortho.tif").is_file():
        ortho = quality["ortho"] = evaluate_ortho(run_dir / "ortho.tif", scene,
                                                  run_dir / "dsm.tif")
        print(f"  orthophoto against the true one: mean |colour error| {ortho['mae']:.1f} / 255, "
              f"SSIM {ortho['ssim']:.3f}; it colours {ortho['coverage']:.1%} of the DSM's cells")
    write_text_atomic(run_dir / "eval.json", json.dumps(quality, indent=1))
    print(f"  report: {write_report(run_dir, REGISTRY)}")
    return summary.exit_status


if __name__ == "__main__":
    sys.exit(main())
