"""Benchmark ``pipeline.scene.view_selection.select_views`` on a synthetic aerial block.

2,000 nadir cameras on a 40 x 50 grid (10 m spacing, 100 m above ground) and ground points,
each seen by the cameras whose 50 m x 50 m footprint holds it (about 25 views per point,
~1M observations). Prints the time of the vectorised scorer and, as a reference, of a plain
Python loop over points on a subset, extrapolated to the whole block.

Usage: python bench/view_selection.py [--points 40000] [--loop-points 400]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipeline.scene.view_selection import angle_weight, depth_ranges_from_points, select_views

GRID = (40, 50)
SPACING_M = 10.0
HEIGHT_M = 100.0
FOOTPRINT_HALF_M = 25.0


def aerial_block(num_points: int, seed: int = 0):
    """(points (P, 3), point_idx (M,), view_idx (M,), centers (V, 3), cams_from_world (V, 4, 4))."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(GRID[0]), np.arange(GRID[1]), indexing="ij")
    centers = np.stack([gx.ravel() * SPACING_M, gy.ravel() * SPACING_M,
                        np.full(gx.size, HEIGHT_M)], axis=1)
    points = np.stack([rng.uniform(0, (GRID[0] - 1) * SPACING_M, num_points),
                       rng.uniform(0, (GRID[1] - 1) * SPACING_M, num_points),
                       rng.normal(0, 2.0, num_points)], axis=1)
    reach = int(np.ceil(FOOTPRINT_HALF_M / SPACING_M))
    offsets = np.arange(-reach, reach + 1)
    ix = np.rint(points[:, 0] / SPACING_M).astype(int)[:, None, None] + offsets[None, :, None]
    iy = np.rint(points[:, 1] / SPACING_M).astype(int)[:, None, None] + offsets[None, None, :]
    ix, iy = np.broadcast_arrays(ix, iy)
    point_idx = np.broadcast_to(np.arange(num_points)[:, None, None], ix.shape)
    ok = (ix >= 0) & (ix < GRID[0]) & (iy >= 0) & (iy < GRID[1])
    ok &= np.abs(ix * SPACING_M - points[:, 0, None, None]) < FOOTPRINT_HALF_M
    ok &= np.abs(iy * SPACING_M - points[:, 1, None, None]) < FOOTPRINT_HALF_M
    view_idx = ix[ok] * GRID[1] + iy[ok]
    # Nadir cameras: x right, y down (along -y world), z forward (down, -z world).
    cams = np.tile(np.eye(4), (len(centers), 1, 1))
    cams[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    cams[:, :3, 3] = -np.einsum("ij,vj->vi", cams[0, :3, :3], centers)
    return points, point_idx[ok], view_idx, centers, cams


def python_loop_scores(points, point_idx, view_idx, centers):
    """Reference: per point, score every pair of its views in Python."""
    order = np.argsort(point_idx, kind="stable")
    point_idx, view_idx = point_idx[order], view_idx[order]
    bounds = np.flatnonzero(np.diff(point_idx)) + 1
    scores: dict[tuple[int, int], float] = {}
    for p, views in zip(point_idx[np.r_[0, bounds]], np.split(view_idx, bounds)):
        rays = centers[views] - points[p]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        for a in range(len(views)):
            for b in range(a + 1, len(views)):
                theta = np.degrees(np.arccos(np.clip(rays[a] @ rays[b], -1, 1)))
                key = (int(views[a]), int(views[b]))
                scores[key] = scores.get(key, 0.0) + float(angle_weight(np.array(theta)))
    return scores


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=40_000)
    parser.add_argument("--loop-points", type=int, default=400)
    args = parser.parse_args()
    points, point_idx, view_idx, centers, cams = aerial_block(args.points)
    print(f"{len(centers)} views, {len(points)} points, {len(point_idx)} observations "
          f"({len(point_idx) / len(points):.1f} views per point)")
    t0 = time.perf_counter()
    neighbors = select_views(points, point_idx, view_idx, centers)
    t_vec = time.perf_counter() - t0
    print(f"select_views: {t_vec:.2f} s; neighbours per view min {min(map(len, neighbors))} "
          f"max {max(map(len, neighbors))}")
    t0 = time.perf_counter()
    depth_ranges_from_points(points, point_idx, view_idx, cams)
    print(f"depth_ranges_from_points: {time.perf_counter() - t0:.2f} s")
    sub = point_idx < args.loop_points
    t0 = time.perf_counter()
    python_loop_scores(points, point_idx[sub], view_idx[sub], centers)
    t_loop = (time.perf_counter() - t0) * len(points) / args.loop_points
    print(f"python loop over points (extrapolated from {args.loop_points}): {t_loop:.1f} s; "
          f"speed-up x{t_loop / t_vec:.0f}")


if __name__ == "__main__":
    main()
