"""``d2hc info SCENE``: what a scene folder holds, as the pipeline will read it (the run config's
``scene`` section sizes the views), what ``scene.max_size_px: auto`` chose, and an estimate of
one view's inference time and memory on this machine (``pipeline.view_cost``)."""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from pipeline.scene.readers import read_run_scene
from pipeline.scene.readers.colmap import DistortedModelError, describe_camera
from pipeline.scene import Scene

# Views without neighbours listed one per line up to this many, then summarised.
MAX_LISTED_WARNINGS = 10


def _stats(values) -> str:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return "n/a"
    return f"min {values.min():.6g} / median {np.median(values):.6g} / max {values.max():.6g}"


def describe_scene(scene: Scene) -> str:
    """A multi-line human-readable summary of ``scene`` (sizes as the network reads them)."""
    lines = [f"scene:   {scene.root}", f"layout:  {scene.layout}", f"views:   {len(scene)}"]
    sizes = Counter((v.width, v.height, v.transform.source_size if v.transform else None)
                    for v in scene.views)
    for (w, h, src), n in sorted(sizes.items(), key=lambda kv: -kv[1]):
        origin = f" (resized/cropped from {src[0]}x{src[1]})" if src is not None else ""
        lines.append(f"size:    {w}x{h}{origin}: {n} view(s)")
    ranged = [v for v in scene.views if v.depth_min is not None and v.depth_max is not None]
    lines.append(f"depth min: {_stats([v.depth_min for v in ranged])}")
    lines.append(f"depth max: {_stats([v.depth_max for v in ranged])}")
    if len(ranged) < len(scene):
        lines.append(f"WARNING: {len(scene) - len(ranged)} view(s) have no depth range")
    lines.append(f"neighbours per view: {_stats([len(v.neighbors) for v in scene.views])}")
    if scene.sparse_points_world is not None:
        lines.append(f"sparse points: {len(scene.sparse_points_world)}")
    lonely = [v for v in scene.views if not v.neighbors]
    for view in lonely[:MAX_LISTED_WARNINGS]:
        lines.append(f"WARNING: view {view.name} ({view.image_path}) has no neighbours")
    if len(lonely) > MAX_LISTED_WARNINGS:
        lines.append(f"WARNING: ... and {len(lonely) - MAX_LISTED_WARNINGS} more views "
                     f"without neighbours ({len(lonely)} in all)")
    return "\n".join(lines)


def describe_distorted_model(error: DistortedModelError) -> str:
    """What ``info`` says of a COLMAP model with lens distortion when no --work-dir is given."""
    rec = error.reconstruction
    registered = [img for img in rec.images.values() if img.has_pose]
    lines = [f"scene:   {error.model_dir}", "layout:  colmap (lens distortion: not read further)",
             f"views:   {len(registered)} registered images", f"sparse points: {len(rec.points3D)}"]
    for cam_id, cam in sorted(rec.cameras.items()):
        lines.append(f"camera {cam_id}: {describe_camera(cam)}")
    lines.append(f"distortion: camera(s) {', '.join(str(i) for i, _ in error.distorted)}; "
                 "`d2hc run SCENE OUT` undistorts the images into OUT/work/undistorted first "
                 "(`d2hc info --work-dir DIR` does it into DIR and reports the undistorted views)")
    return "\n".join(lines)


def max_size_arg(text: str) -> int | str:
    """argparse type of ``--max-size``: "auto" or a number of pixels."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-size expects auto or a number of pixels, got "
                                         f"{text!r}") from None


def run(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_config
    from pipeline.scene.sizing import describe_sizing
    from pipeline.view_cost import estimate_line

    overrides = list(args.set or [])
    if args.max_size is not None:
        overrides.append(f"scene.max_size_px={args.max_size}")
    config = load_run_config(args.config, overrides)
    try:
        scene = read_run_scene(args.scene, config.scene, work_dir=args.work_dir)
    except DistortedModelError as error:
        print(describe_distorted_model(error))
        return 0
    print(describe_scene(scene))
    sizing = describe_sizing(config.scene.max_size_px, scene)
    if sizing:
        print(sizing)
    if len(scene):
        print(estimate_line(config, scene))
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("info", help="summarise a scene folder (layout, views, ranges)")
    parser.add_argument("scene", help="scene folder (BlendedMVS, MVSNet/Tanks or COLMAP layout)")
    parser.add_argument("--max-size", type=max_size_arg, default=None, metavar="PX",
                        help="longest image side after resizing, or auto (default: "
                             "scene.max_size_px, auto: the file size up to 768 px)")
    parser.add_argument("--work-dir", default=None, metavar="DIR",
                        help="where to undistort a COLMAP model with lens distortion")
    parser.add_argument("--config", metavar="FILE",
                        help="run config YAML: its scene section sizes the views, its model and "
                             "cluster sections the estimate")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config value, e.g. scene.max_size_px=null (file size)")
    parser.set_defaults(func=run)
