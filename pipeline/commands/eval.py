"""``d2hc eval PRED.ply GT.ply``: point-cloud precision / recall / F-score and mean distances.

Prints one JSON object on stdout (``fusion.metrics.cloud_metrics`` plus the inputs, the same
keys whatever the flags); with
``--plot OUT.png`` also draws precision and recall against the distance threshold (the Tanks and
Temples curve, prediction downsampled at the smallest tau / 2).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("d2hc.eval")

DEFAULT_TAU_MULTIPLES = (1.0, 2.0, 4.0)


def register(subparsers) -> None:
    """Add the ``eval`` sub-parser."""
    parser = subparsers.add_parser(
        "eval", help="compare a point cloud with a ground-truth cloud",
        description="Tanks-and-Temples precision / recall / F-score at each tau and DTU-style "
                    "accuracy / completeness mean distances; JSON on stdout.")
    parser.add_argument("pred", type=Path, metavar="PRED.ply", help="reconstructed point cloud")
    parser.add_argument("gt", type=Path, metavar="GT.ply", help="ground-truth point cloud")
    parser.add_argument("--tau", type=float, nargs="+", metavar="T",
                        help="distance thresholds in scene units (default: 1, 2 and 4 times the "
                             "ground truth's median point spacing)")
    parser.add_argument("--max-dist", type=float, default=None, metavar="D",
                        help="clip distances at D for the mean distances (DTU uses 20 mm)")
    parser.add_argument("--plot", type=Path, metavar="OUT.png",
                        help="also write a precision / recall versus threshold plot")
    parser.set_defaults(func=run)


def plot_curve(path: Path, curve: dict, taus: list[float], title: str) -> None:
    """Write the precision / recall curve to ``path`` (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    thresholds = np.asarray(curve["thresholds"])
    ax.plot(thresholds, 100 * np.asarray(curve["precision"]), label="precision")
    ax.plot(thresholds, 100 * np.asarray(curve["recall"]), label="recall")
    for tau in taus:
        ax.axvline(tau, color="gray", linestyle="--", linewidth=0.8)
    ax.set_xlabel("distance threshold (scene units)")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Evaluate ``args.pred`` against ``args.gt``; prints JSON, returns 0."""
    from fusion.metrics import cloud_metrics, median_point_spacing, precision_recall_curve
    from pipeline.io.ply import read_ply

    pred, gt = read_ply(args.pred).points, read_ply(args.gt).points
    if len(pred) == 0:
        raise ValueError(f"{args.pred}: the predicted cloud has no points")
    if len(gt) < 2:
        raise ValueError(f"{args.gt}: the ground-truth cloud needs at least 2 points")
    if args.tau:
        taus, tau_source = sorted(args.tau), "given"
    else:
        spacing = median_point_spacing(gt)
        taus, tau_source = [m * spacing for m in DEFAULT_TAU_MULTIPLES], "gt_median_spacing"
    if min(taus) <= 0:
        raise ValueError(f"--tau values must be positive, got {taus}")
    log.info("evaluating %d predicted against %d ground-truth points at tau %s",
             len(pred), len(gt), taus)
    out = {"pred": str(args.pred), "gt": str(args.gt), "tau_source": tau_source,
           "max_dist": args.max_dist, "plot": str(args.plot) if args.plot else None,
           **cloud_metrics(pred, gt, taus, max_dist=args.max_dist)}
    if args.plot:
        thresholds = np.linspace(0, 2 * max(taus), 101)[1:]
        curve = precision_recall_curve(pred, gt, voxel_size=min(taus) / 2, thresholds=thresholds)
        plot_curve(args.plot, curve, taus, f"{args.pred.name} vs {args.gt.name}")
    print(json.dumps(out, indent=2))
    return 0
