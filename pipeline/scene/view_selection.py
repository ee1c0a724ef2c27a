"""Source-view selection and depth ranges from a sparse model (MVSNet's colmap2mvsnet rules).

Convention:
    Points and camera centres are in world coordinates; ``cams_from_world`` are (4, 4) OpenCV
    world-to-camera transforms and depth is the camera z. Observations are two parallel arrays:
    ``(point_idx[m], view_idx[m])`` means sparse point ``point_idx[m]`` is seen by view
    ``view_idx[m]``. Angles are in degrees.

Score (REFERENCE section 3): ``score(i, j) = sum over points seen by both i and j of G(theta)``,
theta being the angle at the point between the rays to the two camera centres, and
``G = exp(-(theta - 5)^2 / (2 * 1^2))`` for theta <= 5, ``exp(-(theta - 5)^2 / (2 * 10^2))`` above.
A view is a neighbour of another only when they share at least one point (score > 0).
"""

from __future__ import annotations

import numpy as np

THETA0_DEG = 5.0
SIGMA_BELOW_DEG = 1.0
SIGMA_ABOVE_DEG = 10.0
# Pairs scored per vectorised batch (bounds memory: ~100 bytes per pair).
PAIRS_PER_BATCH = 4_000_000
# Accumulate scores in a dense (V, V) array up to this many entries, else sort-and-reduce.
DENSE_MAX_ENTRIES = 1 << 24

DEPTH_RANGE_MARGIN = 0.1
"""Default widening of a view's sparse-point depth percentiles into its depth range
(``scene.depth_range_margin`` sets it per run). COLMAP's own is 0.25 (x0.75 / x1.25); 0.1 gives
1.8x finer depth steps on the caliterra photos with no filtered depth lost, and on synthetic
surveys 0.29% of true depths outside the range (``bench/depth_ranges.py``)."""


def _check_observations(points_world, point_idx, view_idx, num_views: int):
    points_world = np.asarray(points_world, dtype=np.float64)
    if points_world.ndim != 2 or points_world.shape[1] != 3:
        raise ValueError(f"points_world must be (P, 3), got shape {points_world.shape}")
    point_idx = np.asarray(point_idx).astype(np.int64, copy=False).ravel()
    view_idx = np.asarray(view_idx).astype(np.int64, copy=False).ravel()
    if point_idx.shape != view_idx.shape:
        raise ValueError(f"point_idx {point_idx.shape} and view_idx {view_idx.shape} must match")
    if point_idx.size and not (0 <= point_idx.min() and point_idx.max() < len(points_world)):
        raise ValueError(f"point_idx must lie in [0, {len(points_world)})")
    if view_idx.size and not (0 <= view_idx.min() and view_idx.max() < num_views):
        raise ValueError(f"view_idx must lie in [0, {num_views})")
    return points_world, point_idx, view_idx


def angle_weight(theta_deg: np.ndarray) -> np.ndarray:
    """G(theta) of MVSNet's view selection, elementwise; ``theta_deg`` in degrees."""
    sigma = np.where(theta_deg <= THETA0_DEG, SIGMA_BELOW_DEG, SIGMA_ABOVE_DEG)
    return np.exp(-((theta_deg - THETA0_DEG) ** 2) / (2.0 * sigma ** 2))


class _Accumulator:
    """Sums weights per upper-triangle key ``i * V + j``: dense for small V, sort-reduce above."""

    def __init__(self, num_views: int):
        self.num_views = num_views
        dense = num_views ** 2 <= DENSE_MAX_ENTRIES
        self.dense = np.zeros(num_views * num_views) if dense else None
        self.keys: list[np.ndarray] = []
        self.sums: list[np.ndarray] = []

    def add(self, keys: np.ndarray, weights: np.ndarray) -> None:
        if self.dense is not None:
            self.dense += np.bincount(keys, weights=weights, minlength=self.dense.size)
        else:
            unique, inverse = np.unique(keys, return_inverse=True)
            self.keys.append(unique)
            self.sums.append(np.bincount(inverse, weights=weights, minlength=unique.size))

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(i, j, score) for every pair i < j with a positive score."""
        if self.dense is not None:
            keys = np.flatnonzero(self.dense)
            sums = self.dense[keys]
        elif self.keys:
            unique, inverse = np.unique(np.concatenate(self.keys), return_inverse=True)
            keys, sums = unique, np.bincount(inverse, weights=np.concatenate(self.sums))
        else:
            keys, sums = np.zeros(0, np.int64), np.zeros(0)
        return keys // self.num_views, keys % self.num_views, sums


def pair_scores(points_world: np.ndarray, point_idx: np.ndarray, view_idx: np.ndarray,
                centers_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scores of all co-observing view pairs.

    Args:
        points_world: (P, 3); point_idx, view_idx: (M,) observations; centers_world: (V, 3).
    Returns:
        (i, j, score): (K,) arrays with i < j, one entry per pair sharing at least one point.
    Duplicate observations count once; a point at a camera centre is ignored for that view.
    """
    centers_world = np.asarray(centers_world, dtype=np.float64)
    if centers_world.ndim != 2 or centers_world.shape[1] != 3:
        raise ValueError(f"centers_world must be (V, 3), got shape {centers_world.shape}")
    num_views = len(centers_world)
    points_world, point_idx, view_idx = _check_observations(points_world, point_idx, view_idx,
                                                             num_views)
    key = np.unique(point_idx * num_views + view_idx)  # sorted by point, then view
    p, v = key // num_views, key % num_views
    rays = centers_world[v] - points_world[p]
    norms = np.linalg.norm(rays, axis=1)
    keep = norms > 0
    p, v, rays = p[keep], v[keep], rays[keep] / norms[keep, None]

    # Per observation: how many later observations share its point (pairs it starts).
    num_obs = len(p)
    group_start = np.flatnonzero(np.r_[True, p[1:] != p[:-1]]) if num_obs else np.zeros(0, int)
    group_size = np.diff(np.r_[group_start, num_obs])
    rank = np.arange(num_obs) - np.repeat(group_start, group_size)
    later = np.repeat(group_size, group_size) - 1 - rank
    pair_end = np.cumsum(later)

    acc = _Accumulator(num_views)
    first = 0
    while first < num_obs:
        # Observations [first, last) start at most PAIRS_PER_BATCH pairs (at least one obs).
        base = pair_end[first - 1] if first else 0
        last = max(int(np.searchsorted(pair_end, base + PAIRS_PER_BATCH, side="right")), first + 1)
        counts = later[first:last]
        a = np.repeat(np.arange(first, last), counts)
        offsets = np.arange(a.size) - np.repeat(np.cumsum(counts) - counts, counts)
        b = a + 1 + offsets
        cos = np.einsum("ij,ij->i", rays[a], rays[b])
        theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        acc.add(v[a] * num_views + v[b], angle_weight(theta))
        first = last
    return acc.result()


def select_views(points_world: np.ndarray, point_idx: np.ndarray, view_idx: np.ndarray,
                 centers_world: np.ndarray,
                 num_neighbors: int = 10) -> list[list[tuple[int, float]]]:
    """Best ``num_neighbors`` source views of every view, by the MVSNet score.

    Args:
        points_world: (P, 3) float64 sparse points.
        point_idx, view_idx: (M,) int observations (point ``point_idx[m]`` seen by ``view_idx[m]``).
        centers_world: (V, 3) camera centres.
    Returns:
        V lists of (view index, score), best first (ties: lower index first); views that share
        no point with any other get an empty list.
    """
    if num_neighbors < 0:
        raise ValueError(f"num_neighbors must be >= 0, got {num_neighbors}")
    num_views = len(np.asarray(centers_world))
    if num_views == 0:
        return []
    i, j, score = pair_scores(points_world, point_idx, view_idx, centers_world)
    rows, cols, vals = np.r_[i, j], np.r_[j, i], np.r_[score, score]
    order = np.lexsort((cols, -vals, rows))
    rows, cols, vals = rows[order], cols[order], vals[order]
    counts = np.bincount(rows, minlength=num_views)
    rank = np.arange(rows.size) - np.repeat(np.cumsum(counts) - counts, counts)
    keep = rank < num_neighbors
    rows, cols, vals = rows[keep], cols[keep], vals[keep]
    bounds = np.cumsum(np.bincount(rows, minlength=num_views))[:-1]
    return [list(zip(c.tolist(), s.tolist()))
            for c, s in zip(np.split(cols, bounds), np.split(vals, bounds))]


def depth_ranges_from_points(points_world: np.ndarray, point_idx: np.ndarray,
                             view_idx: np.ndarray, cams_from_world: np.ndarray,
                             percentiles: tuple[float, float] = (1.0, 99.0),
                             margin: float = DEPTH_RANGE_MARGIN) -> np.ndarray:
    """Per-view depth range from the depths of the sparse points each view observes.

    Args:
        points_world: (P, 3); point_idx, view_idx: (M,) observations;
        cams_from_world: (V, 4, 4) world-to-camera transforms.
        percentiles: low / high percentile of the observed depths (numpy's linear interpolation).
        margin: the range is ``[p_low * (1 - margin), p_high * (1 + margin)]``
            (``DEPTH_RANGE_MARGIN`` by default; COLMAP's own is 0.25); 0 gives the bare
            percentiles.
    Returns:
        (V, 2) float64 ``[depth_min, depth_max]``; NaN for a view with no observed point in front.
    """
    cams_from_world = np.asarray(cams_from_world, dtype=np.float64)
    if cams_from_world.ndim != 3 or cams_from_world.shape[1:] != (4, 4):
        raise ValueError(f"cams_from_world must be (V, 4, 4), got shape {cams_from_world.shape}")
    num_views = len(cams_from_world)
    points_world, point_idx, view_idx = _check_observations(points_world, point_idx, view_idx,
                                                             num_views)
    z_row = cams_from_world[:, 2, :]  # (V, 4): depth = z_row[:3] . X + z_row[3]
    depth = np.einsum("mj,mj->m", z_row[view_idx, :3], points_world[point_idx]) + z_row[view_idx, 3]
    front = depth > 0
    depth, view = depth[front], view_idx[front]
    order = np.lexsort((depth, view))
    depth, view = depth[order], view[order]
    count = np.bincount(view, minlength=num_views)
    start = np.cumsum(count) - count
    out = np.full((num_views, 2), np.nan)
    has = count > 0
    for col, q in enumerate(percentiles):
        pos = q / 100.0 * (count[has] - 1)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, count[has] - 1)
        frac = pos - lo
        z_lo, z_hi = depth[start[has] + lo], depth[start[has] + hi]
        out[has, col] = z_lo + frac * (z_hi - z_lo)
    out[:, 0] *= 1.0 - margin
    out[:, 1] *= 1.0 + margin
    return out
