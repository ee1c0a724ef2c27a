"""The ``d2hc`` console script: a thin dispatcher over ``pipeline.commands``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# Subcommand modules under pipeline.commands, in the order ``d2hc --help`` lists them.
COMMANDS = ("info", "convert", "synth", "depth", "eval", "train", "run", "status")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with one sub-parser per command module."""
    parser = argparse.ArgumentParser(
        prog="d2hc", description="Dense aerial reconstruction with D2HC-RMVSNet, tiled on Dask.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"pipeline.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen command; returns the process exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError, KeyError) as exc:  # user errors: one clear line
        logging.getLogger("d2hc").debug("failure", exc_info=True)
        print(f"d2hc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
