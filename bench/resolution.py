"""Depth accuracy of checkpoints on the same held-out surveys rendered at two sizes.

Run: ``.venv/bin/python bench/resolution.py --checkpoints model/weights/d2hc_aerial.pt OTHER.pt
[--seeds 9000 9001 9002 9003] [--sizes 384x288 768x576] [--views 12] [--reference-views 2]
[--depths 128] [--cache runs/scene_cache]``

The training's validation (``pipeline.training.validate``) as a bench: each seed's survey is
rendered at every size from the same seed (same world, same flight), and each checkpoint
estimates depth for ``--reference-views`` views of each (D hypotheses uniform in inverse depth
over the view's range, 4 source views, the fast path). Prints, per checkpoint and size, the
share of ground-truth pixels within 0.5 / 1 / 2 % relative depth (the mean over seeds, and
per seed), and the drop of within 1 % from the smallest size to each larger one (the quality
issue's resolution goal: at most 0.03).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from configs.loader import apply_overrides
from model.inference import SweepEngine
from pipeline.checkpoints import load_model
from pipeline.runtime import tune_malloc
from pipeline.training.config import TrainConfig
from pipeline.training.validate import validate, validation_scenes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True, type=Path)
    parser.add_argument("--seeds", nargs="+", type=int, default=[9000, 9001, 9002, 9003])
    parser.add_argument("--sizes", nargs="+", default=["384x288", "768x576"])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--reference-views", type=int, default=2)
    parser.add_argument("--depths", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=Path("runs/scene_cache"))
    args = parser.parse_args()
    tune_malloc()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    sizes = [[int(x) for x in s.lower().split("x")] for s in args.sizes]
    config = apply_overrides(TrainConfig(), [
        f"validation.synth_seeds={args.seeds}", f"validation.sizes={sizes}",
        f"validation.views_per_scene={args.views}",
        f"validation.reference_views={args.reference_views}",
        f"validation.depth.num_depths={args.depths}"])
    args.cache.mkdir(parents=True, exist_ok=True)
    groups = validation_scenes(config, args.cache)
    names = [f"{w}x{h}" for w, h in sizes]
    rows = []
    for path in args.checkpoints:
        net, _ = load_model(path)
        engine = SweepEngine(net, "auto", True)
        clock = time.perf_counter()
        per_seed = {}
        for seed_index, seed in enumerate(args.seeds):
            one = {name: [groups[name][seed_index]] for name in names}
            per_seed[seed] = validate(engine, config, args.cache, torch.device("cpu"), one)
        mean = {key: sum(m[key] for m in per_seed.values()) / len(per_seed)
                for key in per_seed[args.seeds[0]]}
        rows.append((path, mean, per_seed, time.perf_counter() - clock))

    print(f"\nseeds {args.seeds}, {args.views} views, {args.reference_views} reference views "
          f"each, D={args.depths}\n")
    print("| checkpoint | size | within 0.5% | within 1% | within 2% | within 1% per seed | "
          f"drop from {names[0]} |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path, pooled, per_seed, _ in rows:
        first = pooled[f"within_1pct@{names[0]}"]
        for name in names:
            seeds = " / ".join(f"{per_seed[s][f'within_1pct@{name}']:.3f}" for s in args.seeds)
            print(f"| {path} | {name} | {pooled[f'within_0.5pct@{name}']:.3f} | "
                  f"{pooled[f'within_1pct@{name}']:.3f} | {pooled[f'within_2pct@{name}']:.3f} | "
                  f"{seeds} | {first - pooled[f'within_1pct@{name}']:+.3f} |")
    print("\n" + ", ".join(f"{p.name}: {s:.0f} s" for p, _, _, s in rows))


if __name__ == "__main__":
    main()
