"""``d2hc status OUT``: per stage done / total, failed keys with their error, elapsed and
estimated remaining time of the run in ``OUT`` (read from the folder; no scheduler needed).

Exit status: 0 when the run is complete, 3 when it is not (running, stopped or incomplete),
2 when ``OUT`` holds no run.
"""

from __future__ import annotations

import argparse

from pipeline.exit_status import EXIT_COMPLETE, EXIT_INCOMPLETE
from pipeline.run_status import format_status, run_status


def run(args: argparse.Namespace) -> int:
    from pipeline.stages.registry import REGISTRY

    status = run_status(args.out, REGISTRY)
    print(format_status(status, max_failures=args.max_failures))
    complete = all(s.total is not None and s.done == s.total for s in status.stages)
    return EXIT_COMPLETE if complete else EXIT_INCOMPLETE


def register(subparsers) -> None:
    parser = subparsers.add_parser("status", help="progress and failures of a d2hc run folder",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="run folder of `d2hc run` (a path or s3://BUCKET/PREFIX)")
    parser.add_argument("--max-failures", type=int, default=20, metavar="N",
                        help="list at most N failed keys (default 20)")
    parser.set_defaults(func=run)
