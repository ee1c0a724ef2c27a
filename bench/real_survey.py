"""A real drone survey end to end: ``d2hc sfm`` on a block of its photos, then ``d2hc run`` on
the workspace and ``d2hc eval --tiepoints``; prints registration, GPS residuals, the tie-point
check and seconds per stage. The photos are read from a folder given on the command line (e.g.
the CC0 survey OpenDroneMap-ja/odm_data_caliterra); nothing of it is committed.

    python bench/real_survey.py PHOTOS --out /tmp/real --photos 40 [--start 0] [--sfm-size 1600]
        [--camera-model SIMPLE_RADIAL] [--refine-camera-model OPENCV|none]
        [--run-size 768] [--estimator network] [--set KEY=VALUE ...] [--skip-run]

``--set`` settings go to ``d2hc run`` (e.g. ``model.passes=coarse_to_fine``); each combination of
them gets a run folder of its own beside the workspace, so settings can be compared on one SfM.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from pipeline.sfm import SfmOptions, run_sfm
from pipeline.sfm.photos import IMAGE_SUFFIXES

from machine import cpu_flags


def block(photos: Path, count: int, folder: Path, start: int = 0) -> Path:
    """``count`` photos of ``photos`` from the ``start``-th (by name), linked into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    names = sorted(p for p in photos.iterdir()
                   if p.suffix.lower() in IMAGE_SUFFIXES)[start:start + count]
    for path in names:
        target = folder / path.name
        if not target.exists():
            target.symlink_to(path.resolve())
    return folder


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("photos", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--photos", dest="count", type=int, default=40)
    parser.add_argument("--sfm-size", type=int, default=1600)
    parser.add_argument("--camera-model", default=SfmOptions.camera_model,
                        help="d2hc sfm's lens model (a workspace made with another one is redone)")
    parser.add_argument("--refine-camera-model", default=SfmOptions.refine_camera_model,
                        help="lens model refined after mapping (none: the mapped one)")
    parser.add_argument("--run-size", default="768")
    parser.add_argument("--estimator", default="network", choices=("network", "planesweep"))
    parser.add_argument("--start", type=int, default=0, help="first photo of the block (by name)")
    parser.add_argument("--set", dest="settings", action="append", default=[],
                        metavar="KEY=VALUE", help="a setting of d2hc run (repeatable)")
    parser.add_argument("--skip-run", action="store_true", help="SfM only")
    args = parser.parse_args()

    print(f"cpu flags: {cpu_flags()}")
    folder = block(args.photos, args.count, args.out / "photos", args.start)
    refine = None if args.refine_camera_model.lower() == "none" else args.refine_camera_model
    started = time.perf_counter()
    result = run_sfm(folder, args.out / "ws", SfmOptions(max_size_px=args.sfm_size,
                                                         camera_model=args.camera_model,
                                                         refine_camera_model=refine))
    sfm_s = time.perf_counter() - started
    r = (result.georeference or {}).get("gps_residuals", {})
    print(f"sfm: {len(result.registered)}/{result.photos} registered "
          f"({100 * len(result.registered) / result.photos:.0f}%), {result.points} points, "
          f"reprojection {result.mean_reprojection_error_px:.2f} px, track "
          f"{result.mean_track_length:.1f}, {result.matcher}; {sfm_s:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in result.seconds.items())})")
    if result.lens_refinement:
        print(f"lens: {'kept' if result.lens_refinement['kept'] else 'not kept'}, "
              f"{result.lens_refinement['reason']}")
    if r:
        print(f"gps: {result.georeference['crs']}, horizontal RMS {r['rms_horizontal_m']:.2f} m, "
              f"vertical RMS {r['rms_vertical_m']:.2f} m, CE90 {r['ce90_m']:.2f} m, LE90 "
              f"{r['le90_m']:.2f} m, {r.get('inliers', r['num'])}/{r['num']} inliers")
    if args.skip_run:
        return 0
    suffix = "".join(f"_{s.rpartition('.')[2]}" for s in args.settings)
    out = args.out / f"run_{args.run_size}_{args.estimator}{suffix}"
    shutil.rmtree(out, ignore_errors=True)
    cli = [sys.executable, "-m", "pipeline.cli"]
    started = time.perf_counter()
    subprocess.run([*cli, "run", str(args.out / "ws"), str(out), "--no-progress", "--set",
                    f"scene.max_size_px={args.run_size}", "--set",
                    f"model.estimator={args.estimator}",
                    *(a for kv in args.settings for a in ("--set", kv))], check=True)
    run_s = time.perf_counter() - started
    stages = json.loads((out / "run.json").read_text()).get("stage_wall_s", {})
    print(f"run: {run_s:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in stages.items())})")
    done = subprocess.run([*cli, "eval", "--tiepoints", str(out)], check=True,
                          capture_output=True, text=True)
    result = json.loads(done.stdout)["tiepoints"]
    noise = result["tie_point_noise"]
    print("| maps | tie points | within 0.1% | 0.25% | 0.5% | 1% | off > 1% | with depth |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = [(name, "all", s) for name, s in result["overall"].items()]
    rows.append(("exact maps (ceiling)", "all", {**noise["exact_maps"], "over_1pct": None,
                                                 "share_with_depth": None}))
    limit = f"own sd <= {100 * noise['precise_rel_sigma']:g}%"
    rows += [(name, limit, s) for name, s in noise["precise"].items()]
    for name, which, s in rows:
        cells = [s[k] for k in ("within_0.1pct", "within_0.25pct", "within_0.5pct",
                                "within_1pct", "over_1pct", "share_with_depth")]
        print(f"| {name} | {which} | "
              + " | ".join("-" if c is None else f"{c:.3f}" for c in cells) + " |")
    print(f"tie points: image noise {noise['sigma_px']:.2f} px, median own depth sd "
          f"{100 * noise['median_rel_depth_sigma']:.3f}%, "
          f"{noise['precise']['depth']['num_points']} of {result['overall']['depth']['num_points']}"
          f" (view, tie point) pairs precise")
    return 0


if __name__ == "__main__":
    sys.exit(main())
