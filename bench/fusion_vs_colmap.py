"""Our consistency filtering + fusion against COLMAP's StereoFusion on the same depth maps.

    .venv/bin/python bench/fusion_vs_colmap.py [--views 16] [--size 320 240] [--threads 1]

Inputs: the ground-truth depth maps of a ``pipeline.synth`` scene with relative Gaussian noise
(``--noise``, 0.3 %) and outliers (``--outliers``, 5 % of the pixels replaced by depths drawn
uniformly within the view's depth range), written once into a COLMAP dense workspace
(``pipeline.colmap_workspace``). COLMAP gets normal maps computed from the noise-free depth
(``--colmap-normals gt``, the best case for its normal check; ``noisy`` uses the perturbed
depth) and its default options (min_num_pixels 5, max_reproj_error 2 px, max_depth_error 0.01,
max_normal_error 10 deg), with ``num_threads`` = ``--threads`` (all cores by default).

What is timed:
    COLMAP: the ``pycolmap.stereo_fusion`` call on the prepared workspace (it reads the depth
        maps, normal maps and images itself, fuses, and writes its PLY).
    ours: from depth maps and colour images already in memory (torch tensors on ``--device``):
        ``fusion.filter_depth`` of every view against its ``--neighbors`` best pair-list
        neighbours, ``view_points`` (back-projection, colours, c_geo, num_consistent) of every
        view, ``concat_view_points`` and ``pipeline.io.ply.write_ply`` of the cloud (xyz double,
        rgb, c_geo float, num_consistent int). Reading the maps from disk is not included
        (``--repeats`` runs; the table shows each method's median, and the split of ours).
The two run alternately, so both see the same machine load. Both clouds are scored with
``fusion.metrics.cloud_metrics`` against the scene's ``gt_points.ply`` at tau = multiples of
the ground sample distance.

On a shared, oversubscribed machine run with ``OMP_WAIT_POLICY=PASSIVE`` when torch has more
than one thread: torch's OpenMP workers otherwise spin after every parallel operation and, on
2 busy cores, made our filtering 3-60x slower (the filter's operations are small, and gain
nothing from intra-op threads anyway; the pipeline parallelises over views).

Goal (issue 4): ours >= 10x faster with an F-score at least as high at every tau.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from fusion.backproject import concat_view_points, view_points
from fusion.consistency import FilterConfig, filter_depth
from fusion.metrics import cloud_metrics
from fusion.normals import normals_from_depth
from pipeline.colmap_workspace import INPUT_TYPE, write_dense_workspace
from pipeline.image_io import read_depth_gt, read_image
from pipeline.io.ply import PlyCloud, read_ply, write_ply
from pipeline.pycolmap_import import pycolmap
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene


def perturb(depth: np.ndarray, noise: float, outliers: float, rng: np.random.Generator):
    """Depth with relative Gaussian noise and a share of pixels replaced by uniform depths
    within the view's range; pixels without depth stay without. Returns (depth, outlier mask)."""
    valid = depth > 0
    out = np.where(valid, depth * (1 + noise * rng.standard_normal(depth.shape)), 0)
    is_outlier = valid & (rng.random(depth.shape) < outliers)
    lo, hi = depth[valid].min(), depth[valid].max()
    out[is_outlier] = rng.uniform(lo, hi, int(is_outlier.sum()))
    return out.astype(np.float32), is_outlier


def prepare(args) -> tuple:
    """Synthesize (or reuse) the scene and write the perturbed workspace; returns what the
    methods need."""
    scene_dir = args.work_dir / f"scene_v{args.views}_{args.size[0]}x{args.size[1]}_s{args.seed}"
    if not (scene_dir / "synth_meta.json").is_file():
        print(f"synthesizing {scene_dir} ...", flush=True)
        synthesize_scene(scene_dir, args.views, tuple(args.size), seed=args.seed)
    meta = json.loads((scene_dir / "synth_meta.json").read_text())
    scene = read_scene(scene_dir, multiple=1)
    rng = np.random.default_rng(args.seed + 1)
    depths, normals, images, outlier_share = [], [], [], []
    for view in scene.views:
        gt = read_depth_gt(view)
        noisy, is_outlier = perturb(gt, args.noise, args.outliers, rng)
        source = gt if args.colmap_normals == "gt" else noisy
        normals.append(normals_from_depth(torch.from_numpy(source), view.K).numpy())
        depths.append(noisy)
        images.append(read_image(view))
        outlier_share.append(is_outlier.mean())
    workspace = args.work_dir / "workspace"
    write_dense_workspace(workspace, scene.views, depths, normals, images)
    gt_points = read_ply(scene_dir / "gt_points.ply").points
    return (scene, meta, workspace, depths, images, gt_points, float(np.mean(outlier_share)))


def run_colmap(workspace: Path, threads: int) -> tuple[float, Path]:
    out = workspace / "colmap_fused.ply"
    options = pycolmap.StereoFusionOptions()
    options.num_threads = threads
    start = time.perf_counter()
    pycolmap.stereo_fusion(str(out), str(workspace), input_type=INPUT_TYPE, output_type="ply",
                           options=options)
    return time.perf_counter() - start, out


def run_ours(scene, depths: list, colors: list, config: FilterConfig, num_neighbors: int,
             out: Path) -> dict:
    """Filter, back-project and write; returns the seconds of each part and in all."""
    cuda = depths[0].is_cuda

    def clock() -> float:
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter()

    start = clock()
    results = []
    for i, view in enumerate(scene.views):
        src = scene.neighbor_indices(i, num_neighbors)
        results.append(filter_depth(depths[i], None, view.K, view.cam_from_world,
                                    torch.stack([depths[j] for j in src]),
                                    np.stack([scene.views[j].K for j in src]),
                                    np.stack([scene.views[j].cam_from_world for j in src]),
                                    config))
    filtered = clock()
    cloud = concat_view_points([view_points(r, view.K, view.cam_from_world, colors[i],
                                            view_index=i)
                                for i, (r, view) in enumerate(zip(results, scene.views))])
    points = cloud.points.cpu().numpy()
    backprojected = clock()
    write_ply(out, PlyCloud(points=points, colors=cloud.colors.cpu().numpy(),
                            attributes={"c_geo": cloud.c_geo.cpu().numpy(),
                                        "num_consistent": cloud.num_consistent.cpu().numpy()}))
    end = clock()
    return {"total": end - start, "filter": filtered - start,
            "backproject": backprojected - filtered, "write": end - backprojected}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.003, help="relative depth noise (sigma)")
    parser.add_argument("--outliers", type=float, default=0.05, help="share of outlier pixels")
    parser.add_argument("--check", choices=("dynamic", "levels", "fixed"), default="dynamic")
    parser.add_argument("--dynamic-lambda", type=float, default=FilterConfig.dynamic_lambda)
    parser.add_argument("--dynamic-tau", type=float, default=FilterConfig.dynamic_tau)
    parser.add_argument("--tau-scaling", choices=("none", "in_frame"), default="in_frame",
                        help="FilterConfig.dynamic_tau_scaling (none = the paper's rule)")
    parser.add_argument("--sampling", choices=("bilinear", "nearest"), default="bilinear")
    parser.add_argument("--neighbors", type=int, default=4, help="our neighbours per view")
    parser.add_argument("--taus-gsd", type=float, nargs="+", default=(1.0, 2.0, 4.0),
                        help="thresholds in ground sample distances")
    parser.add_argument("--colmap-normals", choices=("gt", "noisy"), default="gt")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads and COLMAP num_threads (default: all cores)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs; medians reported")
    parser.add_argument("--work-dir", type=Path,
                        default=Path(tempfile.gettempdir()) / "d2hc_fusion_vs_colmap",
                        help="scene cache and workspace (default: under the temp folder)")
    args = parser.parse_args(argv)
    args.work_dir.mkdir(parents=True, exist_ok=True)
    if args.threads:
        torch.set_num_threads(args.threads)
    pycolmap.logging.minloglevel = 1          # COLMAP's per-image INFO lines off

    scene, meta, workspace, depths, images, gt_points, outlier_share = prepare(args)
    gsd = meta["gsd_m"]
    taus = [m * gsd for m in args.taus_gsd]
    config = FilterConfig(check=args.check, dynamic_lambda=args.dynamic_lambda,
                          dynamic_tau=args.dynamic_tau, dynamic_tau_scaling=args.tau_scaling,
                          sampling=args.sampling)
    depth_tensors = [torch.from_numpy(d).to(args.device) for d in depths]
    color_tensors = [torch.from_numpy(np.ascontiguousarray(c)).to(args.device) for c in images]
    ours_ply = workspace / "ours_fused.ply"
    colmap_s, ours_runs = [], []
    for _ in range(args.repeats):
        seconds, colmap_ply = run_colmap(workspace, args.threads or -1)
        colmap_s.append(seconds)
        ours_runs.append(run_ours(scene, depth_tensors, color_tensors, config, args.neighbors,
                                  ours_ply))
    load = os.getloadavg()[0]
    ours = {k: statistics.median(r[k] for r in ours_runs) for k in ours_runs[0]}
    colmap_median = statistics.median(colmap_s)
    colmap_m = cloud_metrics(read_ply(colmap_ply).points, gt_points, taus)
    ours_m = cloud_metrics(read_ply(ours_ply).points, gt_points, taus)

    print(f"\nscene: {len(scene)} views {args.size[0]}x{args.size[1]}, GSD {gsd:.3f} m, "
          f"noise {args.noise:.2%}, outliers {outlier_share:.2%}, {len(gt_points)} GT points")
    print(f"ours: check={args.check} (lambda {config.dynamic_lambda:g}, tau "
          f"{config.dynamic_tau:g}, tau scaling {config.dynamic_tau_scaling}), sampling "
          f"{config.sampling}, {args.neighbors} neighbours, device {args.device}, torch threads "
          f"{torch.get_num_threads()}; COLMAP: pycolmap {pycolmap.__version__} defaults, "
          f"num_threads {args.threads or -1}, normals from {args.colmap_normals} depth; "
          f"{os.cpu_count()} CPUs, load average {load:.1f} while timing, OMP_WAIT_POLICY "
          f"{os.environ.get('OMP_WAIT_POLICY', 'unset')}")
    print(f"{'':8} {'wall s':>8} {'(min-max)':>13} {'points':>9}  " + "  ".join(
        f"{'F@' + format(m, 'g') + 'gsd':>10} {'P':>6} {'R':>6}" for m in args.taus_gsd))
    rows = (("COLMAP", colmap_median, colmap_s, colmap_m),
            ("ours", ours["total"], [r["total"] for r in ours_runs], ours_m))
    for name, seconds, runs, metrics in rows:
        cells = "  ".join(f"{t['f_score']:>10.4f} {t['precision']:>6.3f} {t['recall']:>6.3f}"
                          for t in metrics["per_tau"])
        spread = f"({min(runs):.3f}-{max(runs):.3f})"
        print(f"{name:8} {seconds:>8.3f} {spread:>13} {metrics['num_pred']:>9}  {cells}")
    print(f"ours, median s: filter {ours['filter']:.3f}, back-projection + colours "
          f"{ours['backproject']:.3f}, PLY write {ours['write']:.3f}")
    speedup = colmap_median / ours["total"]
    f_ok = all(o["f_score"] >= c["f_score"]
               for o, c in zip(ours_m["per_tau"], colmap_m["per_tau"]))
    print(f"speed-up (COLMAP / ours, medians of {args.repeats}): {speedup:.2f}x  "
          f"[goal >= 10x: {'met' if speedup >= 10 else 'NOT met'}]")
    print(f"F-score >= COLMAP at every tau: {'yes' if f_ok else 'NO'}")
    print(f"accuracy / completeness mean (m): COLMAP {colmap_m['accuracy_mean']:.3f} / "
          f"{colmap_m['completeness_mean']:.3f}, ours {ours_m['accuracy_mean']:.3f} / "
          f"{ours_m['completeness_mean']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
