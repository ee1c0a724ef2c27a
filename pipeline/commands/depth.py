"""``d2hc depth SCENE --view NAME --out DIR``: one view's depth and probability maps.

Writes ``NAME_depth.pfm`` and ``NAME_prob.pfm`` (float32, PFM) plus colour-mapped previews
``NAME_depth.png`` and ``NAME_prob.png``, at the size ``scene.max_size_px`` gives (auto: the
file's size up to 768 px) unless ``--max-size``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.config import load_run_config
from pipeline.io.pfm import write_pfm

log = logging.getLogger("d2hc.depth")


def colorize(values: np.ndarray, low: float, high: float, colormap: int,
             valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) values -> (H, W, 3) BGR uint8 preview; invalid pixels black."""
    scaled = np.clip((values - low) / max(high - low, 1e-12), 0.0, 1.0)
    out = cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap)
    if valid is not None:
        out[~valid] = 0
    return out


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from pipeline.image_io import write_png
    from pipeline.inference import DepthInferencer, describe_sweep, resolve_estimator
    from pipeline.scene.readers import read_run_scene

    overrides = list(args.set or [])
    if args.checkpoint:
        overrides.append(f"model.checkpoint={args.checkpoint}")
    if args.depths:
        overrides.append(f"model.depth.num_depths={args.depths}")
    if args.max_size:
        overrides.append(f"scene.max_size_px={args.max_size}")
    config = load_run_config(args.config, overrides)
    config = replace(config, model=resolve_estimator(config.model))
    scene = read_run_scene(args.scene, config.scene, work_dir=args.out)
    index = scene.index_of(args.view)
    view = scene.views[index]
    inferencer = DepthInferencer(config.model)
    log.info("view %s: %dx%d, %d source views, %s on %s", view.name, view.width, view.height,
             min(len(view.neighbors), config.model.num_source_views),
             describe_sweep(scene, index, config.model), inferencer.device)
    start = time.perf_counter()
    depth, prob = inferencer.infer(scene, index)
    log.info("inferred in %.2f s", time.perf_counter() - start)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_pfm(out / f"{view.name}_depth.pfm", depth)
    write_pfm(out / f"{view.name}_prob.pfm", prob)
    write_png(out / f"{view.name}_depth.png",     # colorize gives BGR, write_png takes RGB
              colorize(depth, view.depth_min, view.depth_max, cv2.COLORMAP_TURBO)[..., ::-1])
    write_png(out / f"{view.name}_prob.png", colorize(prob, 0.0, 1.0, cv2.COLORMAP_VIRIDIS)[..., ::-1])
    print(f"{view.name}: depth {np.percentile(depth, 5):.4g}..{np.percentile(depth, 95):.4g} "
          f"(5-95%), mean probability {prob.mean():.3f}; wrote {out}/{view.name}_{{depth,prob}}.{{pfm,png}}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("depth", help="infer one view's depth and probability maps")
    parser.add_argument("scene", help="scene folder (BlendedMVS, MVSNet/Tanks or COLMAP layout)")
    parser.add_argument("--view", required=True, metavar="NAME", help="image file stem, e.g. 00000012")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--checkpoint", metavar="C", help="weights (default: the shipped model)")
    parser.add_argument("--depths", type=int, metavar="D", help="number of depth hypotheses")
    parser.add_argument("--max-size", type=int, metavar="PX",
                        help="longest image side (default: scene.max_size_px, auto: the file "
                             "size up to 768 px)")
    parser.add_argument("--config", metavar="FILE", help="run config YAML (sections scene, model, ...)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config value, e.g. model.estimator=planesweep")
    parser.set_defaults(func=run)
