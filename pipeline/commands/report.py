"""``d2hc report OUT``: write (or rewrite) the run report ``OUT/report.html`` of a run folder, with
its images in ``OUT/report_files/``; works on a finished, running or partial run.

Exit status: 0 when the page is written, 2 when ``OUT`` holds no run.
"""

from __future__ import annotations

import argparse


def run(args: argparse.Namespace) -> int:
    from pipeline.report import write_report
    from pipeline.run_location import is_url
    from pipeline.stages.registry import REGISTRY

    if is_url(args.out):
        raise ValueError(f"d2hc report: OUT {args.out} is a URL; the report reads and writes a "
                         "local run folder: copy it (aws s3 sync URL DIR), then d2hc report DIR")
    # logs what it wrote; NoRunError (a FileNotFoundError): exit 2
    write_report(args.out, REGISTRY)
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("report", help="write the HTML report of a d2hc run folder",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("out", help="run folder of `d2hc run`")
    parser.set_defaults(func=run)
