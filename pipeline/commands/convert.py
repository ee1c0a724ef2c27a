"""``d2hc convert SCENE OUT``: export a scene in MVSNet layout (optionally resized)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.scene.readers import read_scene
from pipeline.writers.mvsnet import write_mvsnet_scene


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    work_dir = Path(args.work_dir) if args.work_dir else out
    scene = read_scene(args.scene, work_dir=work_dir, max_size=args.max_size)
    write_mvsnet_scene(scene, out)
    print(f"wrote {len(scene)} views of {scene.root} ({scene.layout}) to {out} in MVSNet layout")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("convert", help="export a scene in MVSNet layout")
    parser.add_argument("scene", help="scene folder (BlendedMVS, MVSNet/Tanks or COLMAP layout)")
    parser.add_argument("out", help="output folder (its images/ and cams/ must be empty)")
    parser.add_argument("--max-size", type=int, default=None, metavar="PX",
                        help="longest image side after resizing (default: file size)")
    parser.add_argument("--work-dir", default=None, metavar="DIR",
                        help="where to undistort a COLMAP model with lens distortion "
                             "(default: OUT; images go to DIR/undistorted)")
    parser.set_defaults(func=run)
