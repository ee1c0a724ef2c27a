"""``d2hc eval PRED.ply GT.ply``: point-cloud precision / recall / F-score and mean distances;
``d2hc eval --dsm OUT/dsm.tif GT.ply``: the DSM against the ground-truth cloud rasterised on its
grid; ``--ortho OUT/ortho.tif --synth SCENE``: the orthophoto against the generator's truth;
``d2hc eval --tiepoints OUT``: a run's depth maps against the SfM tie points of its COLMAP scene,
beside the flat-plane oracle (no ground truth needed; ``pipeline.tiepoint_eval``).

Prints one JSON object on stdout: with PRED.ply, ``fusion.metrics.cloud_metrics`` plus the
inputs (the same keys whatever the flags), and the keys ``dsm``, ``ortho`` and ``tiepoints``
for those evaluations; ``--tiepoints`` also prints its table on stderr. ``--plot OUT.png``
also draws precision and recall against the distance threshold (the Tanks and Temples curve,
prediction downsampled at the smallest tau / 2). ``--write FILE``
writes ``{"cloud": ..., "dsm": ..., "ortho": ..., "tiepoints": ...}`` (what was evaluated) for
``d2hc report``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger("d2hc.eval")

DEFAULT_TAU_MULTIPLES = (1.0, 2.0, 4.0)


def register(subparsers) -> None:
    """Add the ``eval`` sub-parser."""
    parser = subparsers.add_parser(
        "eval", help="compare a point cloud with a ground-truth cloud (or a DSM, orthophoto, "
                     "a run's depth against its tie points)",
        description="Tanks-and-Temples precision / recall / F-score at each tau and DTU-style "
                    "accuracy / completeness mean distances; the DSM and orthophoto against "
                    "ground truth; a run's depth maps against its SfM tie points; JSON on "
                    "stdout.")
    parser.add_argument("clouds", type=_path_or_url, nargs="*", metavar="PRED.ply GT.ply",
                        help="reconstructed and ground-truth point clouds (with --dsm, the "
                             "ground truth alone is enough)")
    parser.add_argument("--dsm", type=_path_or_url, metavar="DSM.tif",
                        help="also evaluate this DSM against GT.ply rasterised on its grid")
    parser.add_argument("--gsd", type=float, metavar="M",
                        help="ground sample distance for the DSM's within-1-GSD share (default: "
                             "synth_meta.json beside GT.ply, else the DSM's tag)")
    parser.add_argument("--ortho", type=_path_or_url, metavar="ORTHO.tif",
                        help="also evaluate this orthophoto against the true one of --synth")
    parser.add_argument("--synth", type=Path, metavar="SCENE",
                        help="the d2hc synth scene folder the run was made of (for --ortho)")
    parser.add_argument("--tiepoints", type=Path, metavar="OUT",
                        help="also score the run folder OUT's depth maps against the SfM tie "
                             "points of its COLMAP scene, beside a plane fitted to them")
    parser.add_argument("--write", type=Path, metavar="FILE.json",
                        help="also write the results as {cloud, dsm, ortho, tiepoints} (what was "
                             "evaluated; e.g. OUT/eval.json, which d2hc report shows)")
    parser.add_argument("--tau", type=float, nargs="+", metavar="T",
                        help="distance thresholds in scene units (default: 1, 2 and 4 times the "
                             "ground truth's median point spacing)")
    parser.add_argument("--max-dist", type=float, default=None, metavar="D",
                        help="clip distances at D for the mean distances (DTU uses 20 mm)")
    parser.add_argument("--plot", type=Path, metavar="OUT.png",
                        help="also write a precision / recall versus threshold plot")
    parser.set_defaults(func=run)


def _path_or_url(text: str) -> Path | str:
    """A file argument: a path, or a URL on object storage (``s3://bucket/run/dsm.tif``)."""
    from pipeline.run_location import is_url

    return text if is_url(text) else Path(text)


def _fetch_inputs(args: argparse.Namespace, files: contextlib.ExitStack) -> dict[str, str]:
    """Replace the URLs among the clouds, ``--dsm`` and ``--ortho`` by downloaded copies
    (removed when ``files`` closes); returns {copy: URL}, to name the URLs in the results."""
    from pipeline.run_location import fetched, is_url

    names = {}

    def local(value):
        if value is None or not is_url(value):
            return value
        copy = files.enter_context(fetched(value))
        names[str(copy)] = value
        return copy

    args.clouds = [local(c) for c in args.clouds]
    args.dsm, args.ortho = local(args.dsm), local(args.ortho)
    return names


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


def _inputs(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    """(PRED.ply or None, GT.ply or None) from the positional arguments and flags."""
    clouds = list(args.clouds)
    if len(clouds) > 2:
        raise ValueError(f"eval: at most two clouds (PRED.ply GT.ply), got {len(clouds)}")
    if args.ortho is not None and args.synth is None:
        raise ValueError("eval --ortho needs --synth SCENE (the generated scene of the run)")
    if args.dsm is None and args.ortho is None and args.tiepoints is None and len(clouds) != 2:
        raise ValueError("eval: give PRED.ply and GT.ply (or --dsm DSM.tif GT.ply, or "
                         "--tiepoints OUT)")
    if args.tiepoints is not None and args.dsm is None and len(clouds) == 1:
        raise ValueError(f"eval: one cloud ({clouds[0]}) beside --tiepoints; expected PRED.ply "
                         "and GT.ply, or GT.ply with --dsm DSM.tif")
    if args.dsm is not None and not clouds:
        raise ValueError("eval --dsm needs the ground-truth cloud GT.ply")
    if len(clouds) == 2:
        return clouds[0], clouds[1]
    return None, clouds[0] if clouds else None


def _cloud_metrics(args: argparse.Namespace, pred_path: Path, gt_path: Path) -> dict:
    from fusion.metrics import cloud_metrics, median_point_spacing, precision_recall_curve
    from pipeline.io.ply import read_ply

    pred, gt = read_ply(pred_path).points, read_ply(gt_path).points
    if len(pred) == 0:
        raise ValueError(f"{pred_path}: the predicted cloud has no points")
    if len(gt) < 2:
        raise ValueError(f"{gt_path}: the ground-truth cloud needs at least 2 points")
    if args.tau:
        taus, tau_source = sorted(args.tau), "given"
    else:
        spacing = median_point_spacing(gt)
        taus, tau_source = [m * spacing for m in DEFAULT_TAU_MULTIPLES], "gt_median_spacing"
    if min(taus) <= 0:
        raise ValueError(f"--tau values must be positive, got {taus}")
    log.info("evaluating %d predicted against %d ground-truth points at tau %s",
             len(pred), len(gt), taus)
    out = {"pred": str(pred_path), "gt": str(gt_path), "tau_source": tau_source,
           "max_dist": args.max_dist, "plot": str(args.plot) if args.plot else None,
           **cloud_metrics(pred, gt, taus, max_dist=args.max_dist)}
    if args.plot:
        thresholds = np.linspace(0, 2 * max(taus), 101)[1:]
        curve = precision_recall_curve(pred, gt, voxel_size=min(taus) / 2, thresholds=thresholds)
        plot_curve(args.plot, curve, taus, f"{pred_path.name} vs {gt_path.name}")
    return out


def run(args: argparse.Namespace) -> int:
    """Evaluate what the arguments name; prints JSON, returns 0."""
    from pipeline.io.atomic import write_text_atomic

    with contextlib.ExitStack() as files:
        names = _fetch_inputs(args, files)
        parts = _evaluate(args)
    parts = {part: {k: names.get(v, v) if isinstance(v, str) else v for k, v in values.items()}
             if isinstance(values, dict) else values for part, values in parts.items()}
    if args.write:
        write_text_atomic(args.write, json.dumps(parts, indent=1))
    # the cloud's keys at the top level (as before the rasters), the rasters under their names
    print(json.dumps({**parts.get("cloud", {}),
                      **{k: v for k, v in parts.items() if k != "cloud"}}, indent=2))
    return 0


def _evaluate(args: argparse.Namespace) -> dict:
    from pipeline.product_eval import evaluate_dsm, evaluate_ortho
    from pipeline.tiepoint_eval import evaluate_tiepoints, tiepoint_table

    pred_path, gt_path = _inputs(args)
    parts = {}
    if pred_path is not None:
        parts["cloud"] = _cloud_metrics(args, pred_path, gt_path)
    if args.dsm is not None:
        log.info("evaluating the DSM %s against %s", args.dsm, gt_path)
        parts["dsm"] = evaluate_dsm(args.dsm, gt_path, args.gsd)
    if args.ortho is not None:
        log.info("evaluating the orthophoto %s against the truth of %s", args.ortho, args.synth)
        parts["ortho"] = evaluate_ortho(args.ortho, args.synth, args.dsm)
    if args.tiepoints is not None:
        log.info("evaluating the depth maps of %s against its scene's tie points", args.tiepoints)
        parts["tiepoints"] = evaluate_tiepoints(args.tiepoints)
        print(tiepoint_table(parts["tiepoints"]), file=sys.stderr)
    return parts
