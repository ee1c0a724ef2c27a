"""Benchmark the spatial look-ups of a run as the views grow from 1,000 to 10,000.

1. View-to-tile assignment (``tiling.assign_views_to_tiles``: the grid's own index, a binary
   search of each view's bounds against the tile edges, O(V log(rows + cols) + pairs)) against
   the brute-force (V, T) halo intersection it replaces, on an aerial block whose tile count
   grows with the views (about 4 views per tile); both must give the same incidence.
2. Neighbour selection (``pipeline.scene.view_selection.select_views``) on the same block's
   sparse points (~25 observations per point, points grow with the views).
3. The tile plan's and the orthophoto's reading of the views' filter records: ``make_tile_plan``
   and ``ortho_view_sets`` on a run store of V views (one zarr read of the bounds and counts
   for all views, against a read per view before).

Prints the CPU seconds at each size and the ratio to the smallest size (linear growth: x10 at
10,000 against 1,000). Times on a shared machine are noisy: compare ratios.

Usage: python bench/spatial_index.py [--views 1000 3000 10000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import cpu_flags  # noqa: E402
from pipeline.scene.view_selection import select_views  # noqa: E402
from tiling import GroundFrame, TileGrid, assign_views_to_tiles  # noqa: E402

SPACING_M = 30.0
FRAME = GroundFrame(np.eye(3), np.zeros(3))
FOOTPRINT_M = (100.0, 75.0)


def block_bounds(views: int, seed: int = 0) -> np.ndarray:
    """(V, 4) ground bounds of a near-square block of nadir footprints, jittered."""
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(views)))
    r, c = np.divmod(np.arange(views), cols)
    centre = np.stack([c * SPACING_M, r * SPACING_M], axis=1) + rng.normal(0, 3.0, (views, 2))
    half = np.array(FOOTPRINT_M) / 2
    return np.concatenate([centre - half, centre + half], axis=1)


def block_grid(bounds: np.ndarray, views_per_tile: float = 4.0) -> TileGrid:
    """A grid over ``bounds`` with about one tile per ``views_per_tile`` views, halo 5 m."""
    union = np.concatenate([bounds[:, :2].min(axis=0), bounds[:, 2:].max(axis=0)])
    area = np.prod(union[2:] - union[:2])
    side = float(np.sqrt(area * views_per_tile / len(bounds)))
    return TileGrid.covering(FRAME, union, side, halo_m=5.0)


def brute_force(grid: TileGrid, bounds: np.ndarray) -> np.ndarray:
    """(V, T) bool: closed view bounds against closed tile halos, every pair."""
    halos = grid.halo_bounds()
    return ((bounds[:, None, 0] <= halos[None, :, 2]) & (bounds[:, None, 2] >= halos[None, :, 0])
            & (bounds[:, None, 1] <= halos[None, :, 3]) & (bounds[:, None, 3] >= halos[None, :, 1]))


def sparse_block(views: int, points_per_view: int = 40, seed: int = 0):
    """(points, point_idx, view_idx, centres) of the block: each point seen by the cameras whose
    footprint holds it."""
    rng = np.random.default_rng(seed)
    bounds = block_bounds(views, seed)
    centres = np.concatenate([0.5 * (bounds[:, :2] + bounds[:, 2:]), np.full((views, 1), 100.0)],
                             axis=1)
    lo, hi = bounds[:, :2].min(axis=0), bounds[:, 2:].max(axis=0)
    n = views * points_per_view
    points = np.concatenate([rng.uniform(lo, hi, (n, 2)), rng.normal(0, 2.0, (n, 1))], axis=1)
    grid = TileGrid.covering(FRAME, np.concatenate([lo, hi]), SPACING_M)
    assignment = assign_views_to_tiles(grid, bounds)    # candidate views per cell, then exact
    cell = grid.tile_of_uv(points[:, :2])
    counts = np.diff(assignment.tile_ptr)[cell]
    point_idx = np.repeat(np.arange(n), counts)
    start = np.repeat(assignment.tile_ptr[cell], counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    view_idx = assignment.tile_views[start + local]
    p, b = points[point_idx], bounds[view_idx]
    inside = (p[:, 0] >= b[:, 0]) & (p[:, 0] <= b[:, 2]) & (p[:, 1] >= b[:, 1]) & (p[:, 1] <= b[:, 3])
    return points, point_idx[inside], view_idx[inside], centres


def timed(func, repeat: int) -> tuple[float, object]:
    """(best CPU seconds of ``repeat`` calls, the result): CPU, not wall, time, since the
    machine may be shared (the look-ups are single-threaded numpy)."""
    best, result = float("inf"), None
    for _ in range(repeat):
        clock = time.process_time()
        result = func()
        best = min(best, time.process_time() - clock)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[1000, 3000, 10000])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(f"CPU: {cpu_flags()}; CPU seconds, best of {args.repeat}")
    rows = []
    for views in sorted(args.views):
        bounds = block_bounds(views)
        grid = block_grid(bounds)
        t_index, assignment = timed(lambda: assign_views_to_tiles(grid, bounds), args.repeat)
        t_brute, matrix = timed(lambda: brute_force(grid, bounds), 1)
        assert np.array_equal(assignment.matrix(), matrix), "index and brute force differ"
        points, point_idx, view_idx, centres = sparse_block(views)
        t_select, _ = timed(lambda: select_views(points, point_idx, view_idx, centres, 10), 1)
        rows.append((views, grid.num_tiles, len(assignment.tile_views), t_index, t_brute,
                     len(view_idx), t_select))
    print("| views | tiles | pairs | assign (index) s | assign (brute force) s | observations "
          "| select_views s |")
    print("|---|---|---|---|---|---|---|")
    for v, t, p, ti, tb, obs, ts in rows:
        print(f"| {v} | {t} | {p} | {ti:.4f} | {tb:.3f} | {obs} | {ts:.2f} |")
    base = rows[0]
    for row in rows[1:]:
        print(f"{row[0]} vs {base[0]} views: assign (index) x{row[3] / base[3]:.1f}, brute force "
              f"x{row[4] / base[4]:.1f}, select_views x{row[6] / base[6]:.1f}")


if __name__ == "__main__":
    main()
