"""Depth-map and point-cloud accuracy metrics.

Depth maps: abs-rel and the share of pixels within 0.5 / 1 / 2 % relative error, over pixels
with ground truth (gt finite and > 0) where the prediction has depth (and ``mask``, if given).
``kept_fraction`` is the share of ground-truth pixels that are evaluated, so filtered maps show
what filtering removed.

Point clouds (REFERENCE section 5):
    Tanks and Temples: per threshold tau the prediction is voxel-downsampled at tau / 2; precision
    is the share of predicted points within tau of the ground truth, recall the share of ground
    truth points within tau of the prediction, F = 2 P R / (P + R) (0 when both are 0).
    DTU: accuracy = mean distance prediction -> ground truth, completeness = mean distance ground
    truth -> prediction (both on the full, undownsampled prediction; distances clipped at
    ``max_dist`` when given), overall = their mean.
Nearest neighbours use open3d's ``o3d.core.nns.NearestNeighborSearch`` (KD-tree, float64).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

DEPTH_THRESHOLDS = (0.0025, 0.005, 0.01, 0.02)


def _numpy(array) -> np.ndarray:
    return array.detach().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)


def depth_metrics(pred, gt, mask=None) -> dict:
    """Metrics of a (H, W) predicted depth against (H, W) ground truth; numpy or torch inputs.

    Returns ``{"abs_rel", "within_0.25pct", "within_0.5pct", "within_1pct", "within_2pct",
    "kept_fraction", "num_evaluated", "num_gt"}`` (NaN ratios when nothing is evaluated).
    """
    pred, gt = _numpy(pred).astype(np.float64), _numpy(gt).astype(np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} depth maps differ in shape")
    gt_ok = np.isfinite(gt) & (gt > 0)
    evaluated = gt_ok & np.isfinite(pred) & (pred > 0)
    if mask is not None:
        mask = _numpy(mask).astype(bool)
        if mask.shape != gt.shape:
            raise ValueError(f"mask {mask.shape} must match the depth maps' shape {gt.shape}")
        evaluated &= mask
    rel = np.abs(pred[evaluated] - gt[evaluated]) / gt[evaluated]
    num_gt, num = int(gt_ok.sum()), int(evaluated.sum())

    def mean(values: np.ndarray) -> float:
        return float(values.mean()) if num else float("nan")

    out = {"abs_rel": mean(rel)}
    for thresh in DEPTH_THRESHOLDS:
        out[f"within_{thresh * 100:g}pct"] = mean(rel < thresh)
    out["kept_fraction"] = num / num_gt if num_gt else float("nan")
    out["num_evaluated"] = num
    out["num_gt"] = num_gt
    return out


def _points(array, name: str) -> np.ndarray:
    out = _numpy(array).astype(np.float64)
    if out.ndim != 2 or out.shape[1] != 3:
        raise ValueError(f"{name} must be (P, 3) points, got shape {out.shape}")
    if len(out) == 0:
        raise ValueError(f"{name} is empty")
    return np.ascontiguousarray(out)


def nearest_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(Q,) distance from each (Q, 3) query point to its nearest (R, 3) reference point."""
    search = o3c.nns.NearestNeighborSearch(o3c.Tensor(reference))
    if not search.knn_index():
        raise RuntimeError("open3d could not build a KD-tree index")
    _, squared = search.knn_search(o3c.Tensor(query), 1)
    return np.sqrt(squared.numpy()[:, 0])


def median_point_spacing(points, max_samples: int = 20000, seed: int = 0) -> float:
    """Median distance from a point of (P, 3) ``points`` (at most ``max_samples`` of them, drawn
    at random) to its nearest other point."""
    points = _points(points, "points")
    if len(points) < 2:
        raise ValueError("median_point_spacing needs at least 2 points")
    sample = points[np.random.default_rng(seed).permutation(len(points))[:max_samples]]
    search = o3c.nns.NearestNeighborSearch(o3c.Tensor(points))
    if not search.knn_index():
        raise RuntimeError("open3d could not build a KD-tree index")
    _, squared = search.knn_search(o3c.Tensor(np.ascontiguousarray(sample)), 2)
    return float(np.median(np.sqrt(squared.numpy()[:, 1])))


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(P', 3) means of the points in each cubic voxel of ``voxel_size`` (open3d)."""
    cloud = o3d.t.geometry.PointCloud(o3c.Tensor(points))
    return cloud.voxel_down_sample(float(voxel_size)).point.positions.numpy()


def _f_score(precision: float, recall: float) -> float:
    return 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0


def cloud_metrics(pred_points, gt_points, taus: Sequence[float],
                  max_dist: float | None = None) -> dict:
    """Tanks-and-Temples and DTU metrics of (P, 3) predicted against (G, 3) ground-truth points.

    Returns ``{"per_tau": [{"tau", "precision", "recall", "f_score", "num_pred_downsampled"}],
    "accuracy_mean", "completeness_mean", "overall_mean", "num_pred", "num_gt"}``.
    """
    pred, gt = _points(pred_points, "pred_points"), _points(gt_points, "gt_points")
    taus = [float(t) for t in taus]
    if not taus or min(taus) <= 0:
        raise ValueError(f"taus must be one or more positive distances, got {taus}")
    per_tau = []
    for tau in taus:
        down = voxel_downsample(pred, tau / 2)
        precision = float((nearest_distances(down, gt) < tau).mean())
        recall = float((nearest_distances(gt, down) < tau).mean())
        per_tau.append({"tau": tau, "precision": precision, "recall": recall,
                        "f_score": _f_score(precision, recall), "num_pred_downsampled": len(down)})
    to_gt, to_pred = nearest_distances(pred, gt), nearest_distances(gt, pred)
    if max_dist is not None:
        to_gt, to_pred = np.minimum(to_gt, max_dist), np.minimum(to_pred, max_dist)
    accuracy, completeness = float(to_gt.mean()), float(to_pred.mean())
    return {"per_tau": per_tau, "accuracy_mean": accuracy, "completeness_mean": completeness,
            "overall_mean": (accuracy + completeness) / 2, "num_pred": len(pred), "num_gt": len(gt)}


def precision_recall_curve(pred_points, gt_points, voxel_size: float,
                           thresholds: Sequence[float]) -> dict:
    """Precision and recall at each threshold, prediction downsampled once at ``voxel_size``.

    Returns ``{"thresholds", "precision", "recall"}`` lists (the Tanks-and-Temples curve).
    """
    pred, gt = _points(pred_points, "pred_points"), _points(gt_points, "gt_points")
    down = voxel_downsample(pred, voxel_size)
    to_gt, to_pred = np.sort(nearest_distances(down, gt)), np.sort(nearest_distances(gt, down))
    thresholds = np.asarray(thresholds, dtype=np.float64)
    return {"thresholds": thresholds.tolist(),
            "precision": (np.searchsorted(to_gt, thresholds, side="left") / len(to_gt)).tolist(),
            "recall": (np.searchsorted(to_pred, thresholds, side="left") / len(to_pred)).tolist()}
