"""``d2hc train --config configs/train_aerial.yaml --out DIR [--resume] [--steps N]``, and
``d2hc train --out DIR --export FILE`` (the weights of DIR/last.pt, without training state)."""

from __future__ import annotations

import argparse
from pathlib import Path

from configs.loader import apply_overrides, load_yaml


def run(args: argparse.Namespace) -> int:
    from pipeline.training.config import TrainConfig
    from pipeline.training.loop import train

    if args.export:
        from pipeline.checkpoints import export_weights

        meta = export_weights(Path(args.out) / "last.pt", args.export)
        print(f"wrote {args.export}: weights of {Path(args.out) / 'last.pt'} at step "
              f"{meta.get('steps', '?')}")
        return 0
    config = load_yaml(TrainConfig, args.config) if args.config else TrainConfig()
    config = apply_overrides(config, args.set or [])
    last = train(config, Path(args.out), resume=args.resume, max_steps=args.steps)
    print(f"trained to step {last.get('step', 0)}: loss {last.get('loss', float('nan')):.3f}; "
          f"checkpoint {Path(args.out) / 'last.pt'}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("train", help="train DH-RMVSNet (synthetic and/or real scenes)")
    parser.add_argument("--config", metavar="FILE", help="training config YAML (configs/train_*.yaml)")
    parser.add_argument("--out", required=True, metavar="DIR", help="checkpoint and log folder")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/last.pt")
    parser.add_argument("--steps", type=int, metavar="N", help="stop after N more steps")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value")
    parser.add_argument("--export", metavar="FILE",
                        help="write the weights of DIR/last.pt to FILE (no training state) and stop")
    parser.set_defaults(func=run)
