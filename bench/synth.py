"""Benchmark ``d2hc synth``: time to generate a scene, per view, extrapolated to 1,000 views.

Generates one scene with the default config (world, rendering + writing, view selection,
ground-truth cloud) and prints the stage times logged by the writer, the total, the time per
view and a linear extrapolation to 1,000 views (world building and view selection grow about
linearly with the number of views for a fixed overlap).

Usage: python bench/synth.py [--views 100] [--size 192x144] [--seed 0] [--out DIR]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

from pipeline.commands.synth import parse_size
from pipeline.synth import synthesize_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=100)
    parser.add_argument("--size", type=parse_size, default=(192, 144))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="scene folder (default: a temporary one)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="  %(message)s")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "scene"
        start = time.perf_counter()
        synthesize_scene(out, args.views, args.size, args.seed)
        total = time.perf_counter() - start
        size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2 ** 20
    per_view = total / args.views
    print(f"{args.views} views at {args.size[0]}x{args.size[1]}: {total:.1f} s total, "
          f"{per_view * 1e3:.0f} ms per view, {size_mb:.0f} MiB written")
    print(f"extrapolated to 1000 views: {per_view * 1000 / 60:.1f} min")


if __name__ == "__main__":
    main()
