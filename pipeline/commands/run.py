"""``d2hc run SCENE OUT``: the whole tiled pipeline (infer, filter, tile, fuse, merge, dsm, ortho,
report) on Dask.

Exit status: 0 when every stage finished; 3 when the run is incomplete (some views or tiles
failed: ``d2hc status OUT`` lists them; rerunning retries them); 2 for a usage or config error
(including a run folder made with other inputs, see ``--restart-from``); 1 for a crash or a
lost scheduler; 130 after Ctrl-C and 143 after SIGTERM (``OUT/run.json`` says stopped; the same
command continues the run).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys

from pipeline.commands import positive_int
from pipeline.run_location import join
from pipeline.exit_status import EXIT_INCOMPLETE
from pipeline.runner.driver import RunSummary, run_pipeline
from pipeline.runner.execute import Terminated
from pipeline.stages.registry import REGISTRY

log = logging.getLogger("d2hc.run")

EPILOG = (f"exit status: 0 complete; {EXIT_INCOMPLETE} incomplete (failed views or tiles are "
          "listed by `d2hc status OUT`; run again to retry them); 2 usage or config error; "
          "1 crash or lost scheduler; 130 Ctrl-C, 143 SIGTERM. Rerunning on an existing OUT "
          "continues where it stopped.")


def parse_adapt(text: str) -> tuple[int, int]:
    """``MIN:MAX`` -> (min, max) worker counts."""
    try:
        low, high = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--adapt expects MIN:MAX (e.g. 1:8), got {text!r}")
    if not 0 <= low <= high or high < 1:
        raise argparse.ArgumentTypeError(f"--adapt needs 0 <= MIN <= MAX and MAX >= 1, got {text!r}")
    return low, high


def cluster_overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` strings for the cluster flags given on the command line."""
    out = []
    if args.workers is not None:
        out.append(f"cluster.n_workers={args.workers}")
    if args.threads_per_worker is not None:
        out.append(f"cluster.threads_per_worker={args.threads_per_worker}")
    if args.scheduler is not None:
        out.append(f"cluster.scheduler_address={args.scheduler!r}")
    if args.adapt is not None:
        out += [f"cluster.adapt_min={args.adapt[0]}", f"cluster.adapt_max={args.adapt[1]}"]
    return out


def format_summary(summary: RunSummary) -> str:
    """The table printed at the end of a run."""
    lines = [f"d2hc run: {summary.scene} -> {summary.out}",
             f"  {summary.num_views} views of {summary.width}x{summary.height} px, "
             f"{summary.num_tiles} tiles, {summary.num_points:,} points, "
             f"{summary.elapsed_s:.1f} s",
             f"  {'stage':<7}{'done/total':>12}{'failed':>8}{'computed':>10}{'skipped':>9}"
             f"{'wall s':>9}{'task s':>9}"]
    for s in summary.stages:
        total = "?" if s.total is None else str(s.total)
        lines.append(f"  {s.stage:<7}{f'{s.done}/{total}':>12}{s.failed:>8}{s.computed:>10}"
                     f"{s.skipped:>9}{s.wall_s:>9.1f}{s.task_s:>9.1f}")
    out = summary.out
    products = [os.path.basename(p) for p in summary.products]
    lines.append(f"  products in {out}: {', '.join(products) or '(none yet)'}")
    lines.append(f"  also: tiles {join(out, 'tiles')}; maps {join(out, 'store.zarr')}; "
                 f"config {join(out, 'config.yaml')}")
    if summary.complete:
        lines.append("  complete")
    else:
        lines.append(f"  INCOMPLETE: {len(summary.failures)} failed keys (see `d2hc status {out}`); "
                     f"run again to retry them (exit status {EXIT_INCOMPLETE})")
        for f in summary.failures[:10]:
            lines.append(f"    {f.stage} {f.label or f.key}: {f.error}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from pipeline.config import load_run_config

    if args.scheduler is not None and args.scheduler != "synchronous":
        flags = [flag for flag, value in (("--workers", args.workers),
                                          ("--threads-per-worker", args.threads_per_worker))
                 if value is not None]
        if flags:
            raise ValueError(f"{' and '.join(flags)} size the LocalCluster that d2hc starts; with "
                             f"--scheduler {args.scheduler} the tasks run on that cluster's "
                             "workers (start or scale them there)")

    config = load_run_config(args.config, list(args.set or []) + cluster_overrides(args))
    try:
        with stop_on_sigterm():
            summary = run_pipeline(args.scene, args.out, config, restart_from=args.restart_from,
                                   progress=not args.no_progress and sys.stderr.isatty())
    except Terminated as exc:
        print(f"d2hc run: stopped: {exc}; run the same command again to continue",
              file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("d2hc run: interrupted; run the same command again to continue", file=sys.stderr)
        return 130
    print(format_summary(summary))
    return summary.exit_status


@contextlib.contextmanager
def stop_on_sigterm():
    """SIGTERM raises ``Terminated`` in the driver, which then stops as on Ctrl-C (cluster
    closed, ``OUT/run.json`` stopped); a second SIGTERM while it closes ends it at once."""
    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "run", help="reconstruct a scene end to end on a Dask cluster (resumable)",
        description=__doc__.split("\n\n")[0], epilog=EPILOG)
    parser.add_argument("scene", help="scene folder (BlendedMVS, MVSNet/Tanks or COLMAP layout)")
    parser.add_argument("out", help="run folder (created; an existing one is continued): a "
                        "local path or s3://BUCKET/PREFIX (the s3 extra)")
    parser.add_argument("--config", metavar="FILE",
                        help="run config YAML (defaults: configs/pipeline_default.yaml)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config value, e.g. model.estimator=planesweep")
    parser.add_argument("--workers", type=positive_int("--workers"), metavar="N",
                        help="LocalCluster worker processes (default: sized to the machine)")
    parser.add_argument("--threads-per-worker", type=positive_int("--threads-per-worker"),
                        metavar="T",
                        help="tasks each LocalCluster worker runs at once (default 1)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="use this Dask scheduler (tcp://host:8786) instead of a LocalCluster; "
                             "'synchronous' runs every task in this process")
    parser.add_argument("--adapt", type=parse_adapt, metavar="MIN:MAX",
                        help="let the LocalCluster scale between MIN and MAX workers")
    parser.add_argument("--restart-from", choices=REGISTRY.names, metavar="STAGE",
                        help=f"redo STAGE and every stage downstream of it "
                             f"({', '.join(REGISTRY.names)}); needed "
                             "when the config or scene changed in a way that invalidates them")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)
