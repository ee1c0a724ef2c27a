"""``d2hc synth OUT --views N --size WxH --seed S [--style NAME]``: a procedural aerial survey with exact
ground truth, written in the BlendedMVS layout (see ``pipeline.synth.writer``)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from configs.loader import apply_overrides
from pipeline.synth.config import load_style, load_synth_config, style_names
from pipeline.synth.writer import META_FILE, synthesize_scene


def parse_size(text: str) -> tuple[int, int]:
    """``"768x576"`` -> (768, 576); ValueError on anything else."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must look like 768x576, got {text!r}") from exc
    if width < 8 or height < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    return width, height


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise ValueError(f"{out}: folder is not empty (pass --overwrite to replace a scene)")
    if args.style is not None and args.config is not None:
        raise ValueError("give --style or --config, not both (--set applies on top of either)")
    base = load_style(args.style) if args.style is not None else load_synth_config(args.config)
    config = apply_overrides(base, args.set)
    start = time.perf_counter()
    synthesize_scene(out, args.views, args.size, args.seed, config)
    print(f"wrote {args.views} views of {args.size[0]}x{args.size[1]} to {out} "
          f"in {time.perf_counter() - start:.1f} s (metadata: {out / META_FILE})")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "synth", help="generate a synthetic aerial scene (BlendedMVS layout, exact depth)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="output scene folder")
    parser.add_argument("--views", type=int, default=100, help="number of views (default 100)")
    parser.add_argument("--size", type=parse_size, default=(768, 576),
                        help="image size WxH in pixels (default 768x576)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--config", default=None,
                        help="YAML file of SynthConfig ranges (default: built-in defaults, "
                             "see configs/synth_default.yaml)")
    parser.add_argument("--style", default=None, choices=["default", *style_names()],
                        help="a survey style: configs/synth_styles/STYLE.yaml (roles.yaml there "
                             "says which styles tune settings and which are held out)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config field, e.g. --set altitude_m=[80,120]")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty folder")
    parser.set_defaults(func=run)
