"""Depth maps against SfM tie points: relative depth errors at the tie points' pixels, the
shares within tolerances, and the flat-plane oracle.

A view's tie points are the SfM points its image observes. Each is projected into the view; its
depth there (the camera z) is compared with the depth map at its nearest pixel. The flat-plane
oracle scores, on the same points, a plane fitted to those tie points themselves: a scene
that a flat field describes well scores high with the oracle too, so a depth map's score means
something only beside it.

Convention:
    ``cam_from_world`` is (4, 4) world-to-camera with OpenCV axes (x right, y down, z forward);
    ``K`` is (3, 3) with integer pixel centres: pixel (x, y) is the ray ``K^-1 (x, y, 1)``, the
    upper-left pixel's centre is (0, 0). Depth is the camera z. A point at pixel (x, y) is
    looked up at column ``rint(x)``, row ``rint(y)``; a map value that is not finite or not > 0
    is "no depth". The relative error of a depth d against the tie point's depth t is
    ``|d - t| / t``; NaN marks "not evaluated" (no depth there), inf "evaluated and wrong".
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

REL_THRESHOLDS = (0.001, 0.0025, 0.005, 0.01)
"""Relative depth errors the shares are counted at (0.1, 0.25, 0.5 and 1 %)."""
PLANE = "plane"
"""The flat-plane oracle's name beside the maps' names."""


def _camera(K, cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    K, T = np.asarray(K, dtype=np.float64), np.asarray(cam_from_world, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and cam_from_world (4, 4), got {K.shape} and "
                         f"{T.shape}")
    return K, T


def _points(points, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {points.shape}")
    return points


def project_points(points_world, K, cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (N, 2) float64 (x, y), depth (N,) camera z) of ``points_world`` (N, 3).

    Points with depth <= 0 (behind the camera) get NaN pixels.
    """
    K, T = _camera(K, cam_from_world)
    cam = _points(points_world, "points_world") @ T[:3, :3].T + T[:3, 3]
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (cam @ K.T)[:, :2] / depth[:, None]
    pixels[depth <= 0] = np.nan
    return pixels, depth


def nearest_pixels(pixels, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(cols_rows (N, 2) int64, inside (N,) bool): each pixel's nearest pixel centre, and
    whether it lies in the (height, width) image (rows of NaN pixels are outside, (0, 0))."""
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels must be (N, 2), got {pixels.shape}")
    rounded = np.rint(pixels)
    inside = (np.isfinite(rounded).all(axis=1) & (rounded[:, 0] >= 0) & (rounded[:, 0] < width)
              & (rounded[:, 1] >= 0) & (rounded[:, 1] < height))
    return np.where(inside[:, None], rounded, 0).astype(np.int64), inside


def relative_errors(map_depth, tie_depth) -> np.ndarray:
    """(N,) ``|map_depth - tie_depth| / tie_depth``; NaN where ``map_depth`` has no depth."""
    map_depth = np.asarray(map_depth, dtype=np.float64)
    tie_depth = np.asarray(tie_depth, dtype=np.float64)
    if map_depth.shape != tie_depth.shape or map_depth.ndim != 1:
        raise ValueError(f"map_depth {map_depth.shape} and tie_depth {tie_depth.shape} must be "
                         "(N,) arrays of one length")
    has = np.isfinite(map_depth) & (map_depth > 0)
    with np.errstate(invalid="ignore"):
        return np.where(has, np.abs(map_depth - tie_depth) / tie_depth, np.nan)


def fit_plane(points_cam) -> tuple[np.ndarray, float] | None:
    """The least-squares plane ``normal . X = offset`` of (N, 3) camera-frame points (total least
    squares: through the centroid, normal along the least singular vector; ``normal`` (3,) unit,
    facing the camera's z); None with fewer than 3 points or when they are collinear."""
    points = _points(points_cam, "points_cam")
    if len(points) < 3:
        return None
    centroid = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centroid, full_matrices=False)
    if singular[1] <= 1e-9 * max(singular[0], np.finfo(float).tiny):
        return None
    normal = vt[2] if vt[2, 2] >= 0 else -vt[2]
    return normal, float(normal @ centroid)


def plane_depths(normal, offset: float, pixels, K) -> np.ndarray:
    """(N,) depth where the rays of ``pixels`` (N, 2) meet the plane ``normal . X = offset``;
    inf where a ray runs parallel to the plane or meets it behind the camera."""
    K = np.asarray(K, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64)
    rays = np.linalg.solve(K, np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1).T).T
    rays /= rays[:, 2:3]                        # z = 1: the ray's parameter is the depth
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = offset / (rays @ np.asarray(normal, dtype=np.float64))
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.inf)


@dataclass(frozen=True)
class ViewErrors:
    """One view's tie points and the relative depth errors there.

    N counts the view's tie points in front of the camera whose nearest pixel lies in the image.
    Fields: ``pixels`` (N, 2) int64 (column, row); ``tie_depth`` (N,) camera z; ``errors`` by
    name, (N,) float64: one per depth map given, and ``"plane"`` for the flat-plane oracle
    (NaN where ``oracle_on`` has no depth, inf where the plane gives none).
    """

    pixels: np.ndarray
    tie_depth: np.ndarray
    errors: dict[str, np.ndarray]


def view_errors(points_world, K, cam_from_world, depth_maps: Mapping[str, np.ndarray],
                oracle_on: str) -> ViewErrors:
    """The relative errors of each (H, W) map of ``depth_maps`` at the view's tie points
    ``points_world`` (N, 3), and of the plane fitted to those points (in camera coordinates)
    at the same points, scored where ``depth_maps[oracle_on]`` has depth. Without a plane (fewer
    than 3 points, collinear points) the oracle's errors are all NaN."""
    shapes = {np.shape(m) for m in depth_maps.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"depth_maps must be (H, W) maps of one shape, got {sorted(shapes)}")
    if oracle_on not in depth_maps or PLANE in depth_maps:
        raise ValueError(f"oracle_on {oracle_on!r} must name one of the maps "
                         f"{sorted(depth_maps)} (none named {PLANE!r})")
    height, width = next(iter(shapes))
    K, T = _camera(K, cam_from_world)
    projected, depth = project_points(points_world, K, T)
    cols_rows, inside = nearest_pixels(projected, height, width)
    cols_rows, depth, projected = cols_rows[inside], depth[inside], projected[inside]
    errors = {name: relative_errors(np.asarray(m)[cols_rows[:, 1], cols_rows[:, 0]], depth)
              for name, m in depth_maps.items()}
    points_cam = _points(points_world, "points_world")[inside] @ T[:3, :3].T + T[:3, 3]
    plane = fit_plane(points_cam)
    if plane is None:
        oracle = np.full(len(depth), np.nan)
    else:
        oracle = relative_errors(plane_depths(*plane, projected, K), depth)
        oracle = np.where(np.isnan(oracle), np.inf, oracle)
    errors[PLANE] = np.where(np.isnan(errors[oracle_on]), np.nan, oracle)
    return ViewErrors(pixels=cols_rows, tie_depth=depth, errors=errors)


def error_summary(errors, thresholds: Sequence[float] = REL_THRESHOLDS) -> dict:
    """Shares of the (N,) relative ``errors`` (NaN: not evaluated) within each threshold.

    Returns ``{"num_points", "num_with_depth", "share_with_depth", "within_<t>pct" (one per
    threshold, e.g. ``within_0.1pct``), "over_<max>pct", "median_rel_error"}``: N, the evaluated
    (not NaN) count, its share of N, the evaluated shares with error <= each threshold and
    > the largest one, and their median. Ratios are NaN when their denominator is 0; the keys
    depend on ``thresholds`` only.
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim != 1:
        raise ValueError(f"errors must be (N,), got {errors.shape}")
    evaluated = errors[~np.isnan(errors)]
    n, k = len(errors), len(evaluated)
    nan = float("nan")
    out = {"num_points": n, "num_with_depth": k, "share_with_depth": k / n if n else nan}
    for t in thresholds:
        out[f"within_{t * 100:g}pct"] = float(np.mean(evaluated <= t)) if k else nan
    out[f"over_{max(thresholds) * 100:g}pct"] = (float(np.mean(evaluated > max(thresholds)))
                                                 if k else nan)
    out["median_rel_error"] = float(np.median(evaluated)) if k else nan
    return out
