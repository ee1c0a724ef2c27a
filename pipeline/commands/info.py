"""``d2hc info SCENE``: what a scene folder holds, as the pipeline will read it."""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from pipeline.readers import read_scene
from pipeline.readers.colmap import DistortedModelError, describe_camera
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


def run(args: argparse.Namespace) -> int:
    try:
        scene = read_scene(args.scene, work_dir=args.work_dir, max_size=args.max_size)
    except DistortedModelError as error:
        print(describe_distorted_model(error))
        return 0
    print(describe_scene(scene))
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("info", help="summarise a scene folder (layout, views, ranges)")
    parser.add_argument("scene", help="scene folder (BlendedMVS, MVSNet/Tanks or COLMAP layout)")
    parser.add_argument("--max-size", type=int, default=None, metavar="PX",
                        help="longest image side after resizing (default: file size)")
    parser.add_argument("--work-dir", default=None, metavar="DIR",
                        help="where to undistort a COLMAP model with lens distortion")
    parser.set_defaults(func=run)
