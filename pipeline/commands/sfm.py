"""``d2hc sfm PHOTOS WORKSPACE``: structure from motion on a folder of photos with pycolmap,
georeferenced from their GPS; WORKSPACE is then a COLMAP scene for ``d2hc run``.

Exit status: 0 when a model was made (photos left out are listed), 2 for a usage or input
error (no usable photos, none registered), 3 when Dask batches failed (the finished ones are
kept: the same command continues).
"""

from __future__ import annotations

import argparse
import sys

from pipeline.commands import positive_int


def format_result(result) -> str:
    """The lines printed at the end of ``d2hc sfm``."""
    lines = [f"d2hc sfm: {result.workspace}: {len(result.registered)} of {result.photos} photos "
             f"registered, {result.points:,} points, reprojection error "
             f"{result.mean_reprojection_error_px:.2f} px, mean track length "
             f"{result.mean_track_length:.1f} ({result.matcher} matching)"]
    for cam in result.cameras:
        lines.append(f"  camera {cam['camera_id']}: {cam['model']} {cam['width']}x{cam['height']}"
                     f", {cam['photos']} photos")
    lens = result.lens_refinement
    if lens is not None:
        lines.append(f"  lens refinement {'kept' if lens['kept'] else 'not kept'}: "
                     f"{lens['reason']}")
    georef = result.georeference
    if georef is None:
        lines.append("  no georeference: the model is in its own frame (products in a local "
                     "ground frame)")
    else:
        r = georef["gps_residuals"]
        lines.append(f"  georeferenced in {georef['crs']} (model + {georef['offset_m'][:2]} m): "
                     f"camera centres vs GPS RMS {r['rms_horizontal_m']:.2f} m horizontal, "
                     f"{r['rms_vertical_m']:.2f} m vertical, CE90 {r['ce90_m']:.2f} m, LE90 "
                     f"{r['le90_m']:.2f} m ({r['num']} photos)")
        if georef.get("gps_lag_s"):
            lines.append(f"  the GPS fixes lag the shutter by {georef['gps_lag_s']:.2f} s: each "
                         "is fitted to where the camera was when the fix was taken")
    for name, why in sorted({**result.skipped, **result.left_out}.items()):
        lines.append(f"  left out {name}: {why}")
    if result.reused:
        lines.append("  the model of an earlier d2hc sfm with these photos and settings: "
                     "nothing redone")
    else:
        lines.append("  " + ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items()))
    lines.append(f"  next: d2hc run {result.workspace} OUT")
    return "\n".join(lines)


def cluster_from_args(args: argparse.Namespace):
    """(parallel setting, ``ClusterSection`` or None) from the cluster flags; ValueError for
    flags that contradict each other. ``--workers`` / ``--threads-per-worker`` ask for a
    LocalCluster, so under ``--parallel auto`` they mean dask."""
    from pipeline.config import ClusterSection

    sizing = [flag for flag, value in (("--workers", args.workers),
                                       ("--threads-per-worker", args.threads_per_worker))
              if value is not None]
    parallel = args.parallel
    if sizing and args.scheduler not in (None, "synchronous"):
        raise ValueError(f"{' and '.join(sizing)} size the LocalCluster that d2hc starts; with "
                         f"--scheduler {args.scheduler} the tasks run on that cluster's workers")
    if (sizing or args.scheduler) and parallel == "local":
        flags = sizing + (["--scheduler"] if args.scheduler else [])
        raise ValueError(f"{' and '.join(flags)} place Dask tasks; --parallel local runs every "
                         "step in this process (use --parallel dask or auto)")
    if sizing and parallel == "auto":
        parallel = "dask"
    if not sizing and not args.scheduler:
        return parallel, None
    return parallel, ClusterSection(scheduler_address=args.scheduler,
                                    n_workers=args.workers or 0,
                                    threads_per_worker=args.threads_per_worker or 1)


def open_sfm_client(cluster):
    """The client of ``d2hc sfm``'s Dask path (``pipeline.runner.cluster.open_client``): each
    task's share of its host's CPUs becomes torch's thread count, which the tasks read."""
    from pipeline.runner.cluster import open_client

    return open_client(cluster, torch_threads=0)


def run(args: argparse.Namespace) -> int:
    from pipeline.sfm import SfmOptions, run_sfm

    parallel, cluster = cluster_from_args(args)
    options = SfmOptions(max_size_px=args.max_size, matcher=args.matcher, mapper=args.mapper,
                         camera_model=args.camera_model,
                         refine_camera_model=(None if args.refine_camera_model.lower() == "none"
                                              else args.refine_camera_model),
                         refine_principal_point=not args.no_refine_principal_point,
                         gps_accuracy_m=args.gps_accuracy, random_seed=args.seed,
                         num_threads=args.threads,
                         exhaustive_max_photos=args.exhaustive_max, parallel=parallel)
    result = run_sfm(args.photos, args.workspace, options,
                     progress=not args.no_progress and sys.stderr.isatty(), cluster=cluster,
                     open_client=open_sfm_client)
    print(format_result(result))
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "sfm", help="cameras from a folder of photos (pycolmap SfM, georeferenced by GPS)",
        description=__doc__.split("\n\n")[0])
    parser.add_argument("photos", help="folder of photos (JPEG/PNG/TIFF with EXIF)")
    parser.add_argument("workspace", help="COLMAP workspace to write (a rerun continues it)")
    parser.add_argument("--max-size", type=positive_int("--max-size"), default=1600, metavar="PX",
                        help="longest side of the copies features are found on (default 1600)")
    parser.add_argument("--matcher", default="auto",
                        choices=("auto", "exhaustive", "spatial", "sequential"),
                        help="pair selection (auto: exhaustive up to --exhaustive-max photos, "
                             "else spatial by GPS, or sequential without GPS)")
    parser.add_argument("--exhaustive-max", type=positive_int("--exhaustive-max"), default=60,
                        metavar="N", help="largest set matched exhaustively by auto (60)")
    parser.add_argument("--mapper", default="incremental", choices=("incremental", "global"))
    parser.add_argument("--camera-model", default="SIMPLE_RADIAL", metavar="MODEL",
                        help="COLMAP lens model every camera is mapped with (default "
                             "SIMPLE_RADIAL)")
    parser.add_argument("--refine-camera-model", default="OPENCV", metavar="MODEL",
                        help="after mapping, widen every camera to this lens model and refine it "
                             "in a final bundle adjustment, kept when plausible (default OPENCV; "
                             "none: keep the mapped lens)")
    parser.add_argument("--no-refine-principal-point", action="store_true",
                        help="the final adjustment keeps the principal point at the centre")
    parser.add_argument("--gps-accuracy", type=float, default=10.0, metavar="M",
                        help="GPS accuracy in metres: the alignment's RANSAC threshold (10)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="seed of COLMAP's random sampling (default 0; -1: a new seed each "
                             "run); with --threads 1 a rerun gives the same model bit for bit")
    parser.add_argument("--threads", type=int, default=-1, metavar="N",
                        help="threads of every COLMAP step (default -1: all cores; on Dask each "
                             "task's share of its host)")
    parser.add_argument("--parallel", default="auto", choices=("auto", "local", "dask"),
                        help="where copies, features and matching run: local (this process), "
                             "dask (batches as Dask tasks), auto (default: dask with --scheduler, "
                             "--workers or --threads-per-worker, else local: on one machine "
                             "COLMAP's threads already use every core)")
    parser.add_argument("--workers", type=positive_int("--workers"), metavar="N",
                        help="Dask: LocalCluster worker processes (default: sized to the machine)")
    parser.add_argument("--threads-per-worker", type=positive_int("--threads-per-worker"),
                        metavar="T", help="Dask: tasks each LocalCluster worker runs at once (1)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="Dask: use this scheduler (tcp://host:8786) instead of a "
                             "LocalCluster; the workers must see PHOTOS and WORKSPACE at the same "
                             "paths; 'synchronous' runs the batches in this process")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)
