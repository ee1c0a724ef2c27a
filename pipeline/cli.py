"""The ``d2hc`` console script: a thin dispatcher over ``pipeline.commands``.

Errors end in one line on stderr, never a traceback unless ``--debug`` is given:
- exit 2: usage, config and input errors (a file, field or flag named, with what was found
  and what was expected): ValueError, KeyError, FileNotFoundError and the OSErrors of paths
  (not a directory, permission denied...);
- exit 1: anything else (a crash), with its type and message; errors that carry an
  ``exit_status`` (a lost scheduler: the run stopped, resumable) end in "stopped: <message>".
Commands return their own status otherwise (``d2hc run``: 0 complete, 3 incomplete).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback

from pipeline.exit_status import EXIT_CRASHED, EXIT_USAGE

# Subcommand modules under pipeline.commands, in the order ``d2hc --help`` lists them.
COMMANDS = ("info", "sfm", "convert", "synth", "depth", "eval", "train", "run", "status",
            "report")

# OSErrors that a user fixes in the paths or files they gave
_PATH_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError,
                FileExistsError)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser, with one sub-parser per command module (``only``: that command's
    alone, so that ``d2hc sfm`` does not import what ``d2hc run`` needs: 4 s of torch and
    Dask before every command)."""
    parser = argparse.ArgumentParser(
        prog="d2hc", description="Dense aerial reconstruction with D2HC-RMVSNet, tiled on Dask.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an error (and debug logging)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in (only,) if only in COMMANDS else COMMANDS:
        importlib.import_module(f"pipeline.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen command; returns the process exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_in(argv)).parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose or args.debug else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, *_PATH_ERRORS) as exc:   # user errors: one clear line
        _report(args, "error", exc if not isinstance(exc, KeyError) else exc.args[0])
        return EXIT_USAGE
    except Exception as exc:
        if hasattr(exc, "exit_status"):                     # stopped from outside, resumable
            _report(args, "stopped", exc)
            return int(exc.exit_status)
        _report(args, "crashed", f"{type(exc).__name__}: {exc}")
        if not args.debug:
            print(f"d2hc {args.command}: (run with --debug for the traceback)", file=sys.stderr)
        return EXIT_CRASHED


def _command_in(argv: list[str]) -> str | None:
    """The command ``argv`` names (its first word that is not an option), None before one."""
    return next((word for word in argv if not word.startswith("-")), None)


def _report(args: argparse.Namespace, kind: str, message) -> None:
    if args.debug:
        traceback.print_exc()
    first = str(message).strip().splitlines()
    print(f"d2hc {args.command}: {kind}: {first[0] if first else message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
