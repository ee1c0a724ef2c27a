"""Per-view depth ranges from sparse points: how tight they are and how often the truth falls
outside them.

Run: ``.venv/bin/python bench/depth_ranges.py [--seeds 6000 6001 6002 6003] [--views 12]
[--size 384x288] [--tie-points 1000] [--work /tmp/d2hc_ranges]``

For each held-out survey (``d2hc synth``), tie points are drawn as a structure-from-motion
model would have them: random surface pixels of every view back-projected with their true
depth, each observed by every view whose true depth agrees with it (0.5%). The range of a view
is then ``pipeline.scene.view_selection.depth_ranges_from_points`` of the points it observes, for
several percentile / margin settings; the COLMAP reader uses (1, 99) and
``scene.depth_range_margin`` (0.1 by default; COLMAP's own is 0.25, x0.75 / x1.25). Printed per setting, over all views of all seeds: the share of ground-truth
pixels outside the range (the depth the sweep can never find), the range's width in inverse
depth relative to the generator's cam-file range (the true min / max widened by 5%: one
hypothesis step scales with it), and the worst view's share outside.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipeline.image_io import read_depth_gt
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene
from pipeline.scene.view_selection import depth_ranges_from_points

SETTINGS = (((0.0, 100.0), 0.0), ((1.0, 99.0), 0.25), ((1.0, 99.0), 0.10), ((1.0, 99.0), 0.05),
            ((2.0, 98.0), 0.05), ((5.0, 95.0), 0.05), ((0.5, 99.5), 0.05))


def tie_points(scene, depths, per_view: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (P, 3), point_idx (M,), view_idx (M,)) observed as a sparse model would have."""
    points = []
    for view, depth in zip(scene.views, depths):
        ys, xs = np.nonzero(depth > 0)
        pick = rng.choice(len(xs), size=min(per_view, len(xs)), replace=False)
        pixels = np.stack([xs[pick], ys[pick], np.ones(len(pick))], axis=1)
        cam = (pixels @ np.linalg.inv(view.K).T) * depth[ys[pick], xs[pick]][:, None]
        world = (cam - view.cam_from_world[:3, 3]) @ view.cam_from_world[:3, :3]
        points.append(world)
    points = np.concatenate(points)
    point_idx, view_idx = [], []
    for j, (view, depth) in enumerate(zip(scene.views, depths)):
        cam = points @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = cam @ view.K.T
            u, v = np.rint(px[:, 0] / z), np.rint(px[:, 1] / z)
        h, w = depth.shape
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.flatnonzero(inside)
        d = depth[v[idx].astype(int), u[idx].astype(int)]
        seen = idx[(d > 0) & (np.abs(d - z[idx]) <= 0.005 * z[idx])]
        point_idx.append(seen)
        view_idx.append(np.full(len(seen), j))
    return points, np.concatenate(point_idx), np.concatenate(view_idx)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[6000, 6001, 6002, 6003])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--size", default="384x288")
    parser.add_argument("--tie-points", type=int, default=1000)
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_ranges"))
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    results = {s: {"outside": [], "width": [], "worst": 0.0} for s in SETTINGS}
    for seed in args.seeds:
        folder = args.work / f"scene_{seed}_{args.views}v_{size[0]}x{size[1]}"
        if not (folder / "synth_meta.json").is_file():
            synthesize_scene(folder, args.views, size=size, seed=seed)
        scene = read_scene(folder)
        depths = [read_depth_gt(v) for v in scene.views]
        points, point_idx, view_idx = tie_points(scene, depths, args.tie_points,
                                                 np.random.default_rng(seed))
        cams = np.stack([v.cam_from_world for v in scene.views])
        for setting in SETTINGS:
            ranges = depth_ranges_from_points(points, point_idx, view_idx, cams, *setting)
            for view, depth, (lo, hi) in zip(scene.views, depths, ranges):
                truth = depth[depth > 0]
                outside = float(((truth < lo) | (truth > hi)).mean())
                width = (1 / lo - 1 / hi) / (1 / view.depth_min - 1 / view.depth_max)
                results[setting]["outside"].append(outside)
                results[setting]["width"].append(width)
                results[setting]["worst"] = max(results[setting]["worst"], outside)
    print(f"\nseeds {args.seeds}, {args.views} views at {args.size}, {args.tie_points} tie "
          "points drawn per view\n")
    print("| percentiles | margin | truth outside (mean over views) | worst view | "
          "inverse-depth width / cam-file range |")
    print("| --- | --- | --- | --- | --- |")
    for (percentiles, margin), r in results.items():
        print(f"| {percentiles[0]:g}-{percentiles[1]:g} | {margin:g} | {np.mean(r['outside']):.5f} "
              f"| {r['worst']:.4f} | {np.mean(r['width']):.3f} |")


if __name__ == "__main__":
    main()
