"""Precision of a fused cloud near SfM tie points, without ground truth: the share of fused
points over a tie point's patch of surface that lie within ``tau`` of that surface.

A tie point's surface is the least-squares plane through its ``num_neighbors`` nearest other
tie points (its own position is not used, so a tie point off its neighbours' plane shows up
rather than defining the surface). A fused point belongs to its nearest tie point; it is *near*
it when its distance to the tie point along that plane (the tangential part of the offset) is
below ``tau``, and *precise* when its distance to the plane is below ``tau`` as well. The
tangential neighbourhood is a cylinder through the surface, not a ball: every point in a ball
of radius tau around a tie point on its plane would be within tau of the plane by construction.

Convention: points are (N, 3) in one world frame (any units; ``tau`` in the same units).
"""

from __future__ import annotations

import numpy as np
import open3d.core as o3c



def _as_points(array, name: str) -> np.ndarray:
    out = np.ascontiguousarray(np.asarray(array, dtype=np.float64))
    if out.ndim != 2 or out.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3) points, got shape {out.shape}")
    return out


def _knn(reference: np.ndarray, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(Q, k) indices into ``reference`` and distances of each query's k nearest points."""
    search = o3c.nns.NearestNeighborSearch(o3c.Tensor(np.ascontiguousarray(reference)))
    if not search.knn_index():
        raise RuntimeError("open3d could not build a KD-tree index")
    index, squared = search.knn_search(o3c.Tensor(np.ascontiguousarray(query)), k)
    return index.numpy().astype(np.int64), np.sqrt(squared.numpy())


def local_planes(tie_points: np.ndarray, num_neighbors: int = 8
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per tie point the plane through its ``num_neighbors`` nearest other tie points:
    (T, 3) unit normals and (T, 3) points on the planes (the neighbours' centroids)."""
    ties = _as_points(tie_points, "tie_points")
    if len(ties) < num_neighbors + 1 or num_neighbors < 3:
        raise ValueError(f"local planes need num_neighbors >= 3 and more tie points than "
                         f"that, got {len(ties)} points and num_neighbors {num_neighbors}")
    index, _ = _knn(ties, ties, num_neighbors + 1)
    neighbours = ties[index[:, 1:]]                                   # (T, k, 3), self dropped
    centroid = neighbours.mean(axis=1)
    _, _, vt = np.linalg.svd(neighbours - centroid[:, None], full_matrices=False)
    return vt[:, 2], centroid                                         # least-variance axis


def cloud_precision_at_tiepoints(cloud, tie_points, tau: float, num_neighbors: int = 8) -> dict:
    """Share of the fused points near a tie point that lie within ``tau`` of its surface
    (module doc). ``cloud`` (P, 3), ``tie_points`` (T, 3).

    Returns ``{"tau", "num_near", "num_tie_points_near", "precision"}``: how many fused points
    are near some tie point, how many tie points have one, and the share of those points within
    tau of the surface (NaN when none is near)."""
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    points, ties = _as_points(cloud, "cloud"), _as_points(tie_points, "tie_points")
    normals, origins = local_planes(ties, num_neighbors)
    if len(points) == 0:
        return {"tau": float(tau), "num_near": 0, "num_tie_points_near": 0,
                "precision": float("nan")}
    owner = _knn(ties, points, 1)[0][:, 0]
    offset = points - ties[owner]
    normal = normals[owner]
    along = np.linalg.norm(offset - (offset * normal).sum(axis=1, keepdims=True) * normal, axis=1)
    off_surface = np.abs(((points - origins[owner]) * normal).sum(axis=1))
    near = along < tau
    num_near = int(near.sum())
    return {"tau": float(tau), "num_near": num_near,
            "num_tie_points_near": int(len(np.unique(owner[near]))),
            "precision": float((off_surface[near] < tau).mean()) if num_near else float("nan")}
