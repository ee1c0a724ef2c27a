"""Tuning the adaptive check on the tuning styles only: F of a grid of filter settings, scored
in-process on depth maps that ``bench/filter_styles.py`` already inferred.

Run (after ``bench/filter_styles.py`` made the runs in the same ``--work``):
``.venv/bin/python bench/filter_tune.py [--styles photographic ...] [--seeds 7100]
[--views 24] [--size 384x288] [--steps 1 2 3] [--powers 0 0.5] [--reproj 1 2]
[--parallax 0 0.25] [--support 1.5 2 3] [--groundtruth] [--work /tmp/d2hc_filter_styles]``

The styles default to the tuning ones of ``configs/synth_styles/roles.yaml``: a held-out style
named here is refused, so the choice never sees one. Each setting filters every view as the
filter stage does and scores the kept points against the ground-truth points at 1 and 2.5
ground sample distances (``filter_styles.filtered_cloud``, ``cloud_score``); ``--groundtruth``
adds the scene's true depth through each setting.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import time
from pathlib import Path

import numpy as np

from filter_styles import BASE, cloud_score, depth_maps, filtered_cloud
from machine import cpu_flags
from pipeline.config import load_run_config
from pipeline.io.ply import read_ply
from pipeline.scene.readers import read_scene
from pipeline.synth.config import style_roles


def grid(args) -> dict[str, list[str]]:
    named = {"default": [], "fixed": ["filter.check=fixed"]}
    for s, p, r, w, n in itertools.product(args.steps, args.powers, args.reproj, args.parallax,
                                           args.support):
        named[f"adaptive steps {s:g} power {p:g} reproj {r:g} parallax {w:g} support {n:g}"] = [
            "filter.check=adaptive", f"filter.adaptive_sigma_steps={s}",
            f"filter.adaptive_prob_power={p}", f"filter.adaptive_max_reproj_px={r}",
            f"filter.adaptive_parallax_px={w}", f"filter.adaptive_min_support={n}"]
    return named


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    roles = style_roles()
    parser.add_argument("--styles", nargs="+", default=roles["tuning"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[7100])
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--size", default="384x288")
    parser.add_argument("--steps", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    parser.add_argument("--powers", type=float, nargs="+", default=[0.0, 0.5])
    parser.add_argument("--reproj", type=float, nargs="+", default=[1.0])
    parser.add_argument("--parallax", type=float, nargs="+", default=[0.0])
    parser.add_argument("--support", type=float, nargs="+", default=[1.5, 2.0, 3.0])
    parser.add_argument("--groundtruth", action="store_true",
                        help="also score each setting on the true depth maps")
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_filter_styles"))
    args = parser.parse_args()
    held = sorted(set(args.styles) & set(roles["held_out"]))
    if held:
        parser.error(f"held-out styles {held} are never used for tuning (roles.yaml)")
    logging.basicConfig(level=logging.WARNING)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    named = grid(args)
    results: dict[str, dict[str, dict]] = {name: {} for name in named}
    for style, seed in itertools.product(args.styles, args.seeds):
        scene_dir = args.work / f"{style}_{seed}_{args.views}v_{size[0]}x{size[1]}"
        scene = read_scene(scene_dir)
        gsd = json.loads((scene_dir / "synth_meta.json").read_text())["gsd_m"]
        gt = read_ply(scene_dir / "gt_points.ply").points
        sources = {"network": args.work / f"run_{scene_dir.name}_network"}
        if args.groundtruth:
            sources["true depth"] = None
        for label, source in sources.items():
            depths, probs = depth_maps(scene, source)
            clock = time.perf_counter()
            for name, overrides in named.items():
                config = load_run_config(None, BASE + overrides)
                found = results[name][f"{style} {seed} {label}"] = cloud_score(
                    filtered_cloud(scene, depths, probs, config), gt, gsd)
                print(f"  {name}: F@1 {found['f1']:.3f} P {found['p1']:.3f} "
                      f"R {found['r1']:.3f}", flush=True)
            print(f"{style} {seed} {label}: {len(named)} settings in "
                  f"{time.perf_counter() - clock:.0f} s", flush=True)
    keys = list(next(iter(results.values())))
    print(f"\nCPU flags: {cpu_flags()}; tuning on {keys}")
    print("| setting | " + " | ".join(f"F@1 {k}" for k in keys) + " | mean F@1 | mean P@1 | "
          "mean R@1 | mean F@2.5 |")
    print("| --- |" + " --- |" * (len(keys) + 4))

    def mean(name, key):
        return float(np.mean([results[name][k][key] for k in keys]))

    for name in sorted(named, key=lambda n: -mean(n, "f1")):
        cells = " | ".join(f"{results[name][k]['f1']:.3f}" for k in keys)
        print(f"| {name} | {cells} | {mean(name, 'f1'):.3f} | {mean(name, 'p1'):.3f} | "
              f"{mean(name, 'r1'):.3f} | {mean(name, 'f2.5'):.3f} |")


if __name__ == "__main__":
    main()
