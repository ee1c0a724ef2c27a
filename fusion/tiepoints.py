"""Depth maps against SfM tie points: relative depth errors at the tie points' pixels, the
shares within tolerances, and the flat-plane oracle.

A view's tie points are the SfM points its image observes. Each is projected into the view; its
depth there (the camera z) is compared with the depth map at its nearest pixel. The flat-plane
oracle scores, on the same points, a plane fitted to those tie points themselves: a scene
that a flat field describes well scores high with the oracle too, so a depth map's score means
something only beside it.

Tie points are measurements too: a point triangulated from a few images over a short baseline
has a depth error of its own. ``triangulation_covariances`` gives each point's first-order
covariance from its observations (pixel noise ``sigma_px`` on every image point, estimated by
``pixel_sigma`` from the model's residuals); ``depth_sigmas`` its standard deviation along a
view's camera z; ``exact_map_shares`` what depth maps without any error would score against such
noisy tie points: the ceiling of the shares within each tolerance.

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
import torch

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
    Fields: ``index`` (N,) int64, which of the given points they are; ``pixels`` (N, 2) int64
    (column, row); ``tie_depth`` (N,) camera z; ``errors`` by name, (N,) float64: one per depth
    map given, and ``"plane"`` for the flat-plane oracle (NaN where ``oracle_on`` has no depth,
    inf where the plane gives none).
    """

    index: np.ndarray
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
    return ViewErrors(index=np.flatnonzero(inside), pixels=cols_rows, tie_depth=depth,
                      errors=errors)


def _observation_jacobians(points, point_idx, image_idx, K, cams_from_world):
    """(projected (M, 2), jacobians (M, 2, 3)): each observation's projection and its
    derivative by the world point (pinhole ``K`` (C, 3, 3), ``cams_from_world`` (C, 4, 4))."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(cams_from_world, dtype=np.float64)
    R, t = T[image_idx, :3, :3], T[image_idx, :3, 3]
    cam = np.einsum("mij,mj->mi", R, points[point_idx]) + t
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    k = K[image_idx]
    fx, fy, skew = k[:, 0, 0], k[:, 1, 1], k[:, 0, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (fx * x + skew * y) / z + k[:, 0, 2]
        v = fy * y / z + k[:, 1, 2]
        d_cam = np.zeros((len(z), 2, 3))
        d_cam[:, 0, 0], d_cam[:, 0, 1] = fx / z, skew / z
        d_cam[:, 0, 2] = -(fx * x + skew * y) / z**2
        d_cam[:, 1, 1], d_cam[:, 1, 2] = fy / z, -fy * y / z**2
    return np.stack([u, v], axis=1), d_cam @ R


def _observations(points, point_idx, image_idx, num_images: int):
    points = _points(points, "points")
    point_idx = np.asarray(point_idx, dtype=np.int64)
    image_idx = np.asarray(image_idx, dtype=np.int64)
    if point_idx.shape != image_idx.shape or point_idx.ndim != 1:
        raise ValueError(f"point_idx {point_idx.shape} and image_idx {image_idx.shape} must be "
                         "(M,) arrays of one length")
    if len(point_idx) and (point_idx.min() < 0 or point_idx.max() >= len(points)
                           or image_idx.min() < 0 or image_idx.max() >= num_images):
        raise ValueError("point_idx / image_idx index outside the points / images given")
    return points, point_idx, image_idx


def pixel_sigma(points, point_idx, image_idx, observed_pixels, K, cams_from_world) -> float:
    """The image points' noise (px): the RMS of the reprojection residuals of ``points``
    (P, 3) at their ``observed_pixels`` (M, 2) (observation m: point ``point_idx[m]`` in image
    ``image_idx[m]``), corrected for the 3 coordinates each point fits (2M - 3P degrees of
    freedom). NaN with no degree of freedom left."""
    points, point_idx, image_idx = _observations(points, point_idx, image_idx, len(K))
    projected, _ = _observation_jacobians(points, point_idx, image_idx, K, cams_from_world)
    residual = projected - np.asarray(observed_pixels, dtype=np.float64)
    dof = 2 * len(point_idx) - 3 * len(np.unique(point_idx))
    return float(np.sqrt(np.sum(residual**2) / dof)) if dof > 0 else float("nan")


def triangulation_covariances(points, point_idx, image_idx, K, cams_from_world,
                              sigma_px: float) -> np.ndarray:
    """(P, 3, 3) first-order covariance of each triangulated point of ``points`` (P, 3) from its
    observations (point ``point_idx[m]`` seen by image ``image_idx[m]``; pinhole ``K`` (C, 3, 3),
    ``cams_from_world`` (C, 4, 4)), every image point with isotropic noise ``sigma_px``:
    ``sigma_px**2 (sum_m J_m^T J_m)^-1``, J the projection's derivative. Points whose rays
    cannot fix them (one observation, parallel rays) get inf."""
    points, point_idx, image_idx = _observations(points, point_idx, image_idx, len(K))
    _, J = _observation_jacobians(points, point_idx, image_idx, K, cams_from_world)
    info = np.zeros((len(points), 3, 3))
    np.add.at(info, point_idx, np.einsum("mki,mkj->mij", J, J))
    scale = np.maximum(np.abs(info).max(axis=(1, 2)), np.finfo(float).tiny)
    well_posed = np.linalg.cond(info / scale[:, None, None]) < 1e12
    cov = np.full((len(points), 3, 3), np.inf)
    cov[well_posed] = np.linalg.inv(info[well_posed]) * sigma_px**2
    return cov


def depth_sigmas(covariances, cam_from_world) -> np.ndarray:
    """(N,) standard deviation of the camera z (depth) of points with ``covariances``
    (N, 3, 3) in the view ``cam_from_world`` (4, 4)."""
    axis = np.asarray(cam_from_world, dtype=np.float64)[2, :3]
    with np.errstate(invalid="ignore"):
        variance = np.einsum("i,nij,j->n", axis, np.asarray(covariances, np.float64), axis)
    return np.sqrt(np.where(np.isnan(variance), np.inf, variance))


def exact_map_shares(rel_sigmas, thresholds: Sequence[float] = REL_THRESHOLDS) -> dict:
    """What a depth map without error would score against tie points whose relative depth
    errors are Gaussian with standard deviations ``rel_sigmas`` (N,): ``{"within_<t>pct": mean
    of P(|e| <= t)}`` per threshold (NaN for no point), the ceiling of ``error_summary``'s shares."""
    sigma = np.asarray(rel_sigmas, dtype=np.float64)
    out = {}
    for t in thresholds:
        with np.errstate(divide="ignore"):   # sigma 0: erf(inf) = 1; sigma inf: erf(0) = 0
            p = torch.special.erf(torch.as_tensor(np.asarray(t / (np.sqrt(2) * sigma)))).numpy()
        out[f"within_{t * 100:g}pct"] = float(np.mean(p)) if len(sigma) else float("nan")
    return out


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
