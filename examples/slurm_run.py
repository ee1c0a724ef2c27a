"""``d2hc run`` on a SLURM cluster through dask-jobqueue: the README's recipe, runnable.

The script starts a Dask scheduler here, lets dask-jobqueue submit worker jobs with ``sbatch``
(adaptively, between ``--min-jobs`` and ``--max-jobs``), hands the client to ``run_pipeline``
and prints the summary. Every worker job must see SCENE and OUT at the same paths and import
this d2hc (the job runs this script's Python, ``sys.executable``).

Usage:
    python examples/slurm_run.py SCENE OUT [--cores 2] [--memory 4GB] [--walltime 00:30:00]
        [--max-jobs 1] [--queue PARTITION] [--gpu] [--set key=value ...] [--config my_run.yaml]

Exit status: 0 when the run completed, 3 when it finished incomplete (as ``d2hc run``).
"""

from __future__ import annotations

import argparse
import sys


def slurm_cluster(args):
    """The ``SLURMCluster`` of ``args``: one worker process per job, single-threaded tasks
    (d2hc sizes torch threads per worker), torch and the stages imported as each worker starts
    (``pipeline.worker_preload``), ``GPU=1`` resources and ``--gres`` with ``--gpu``."""
    from dask_jobqueue import SLURMCluster

    extra_args = ["--preload", "pipeline.worker_preload"]
    extra_args += ["--resources", "GPU=1"] if args.gpu else []
    directives = ["--gres=gpu:1"] if args.gpu else []
    return SLURMCluster(cores=args.cores, processes=1, memory=args.memory,
                        walltime=args.walltime, queue=args.queue, python=sys.executable,
                        worker_extra_args=extra_args, job_extra_directives=directives,
                        local_directory=args.local_directory, log_directory=args.log_directory)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene")
    parser.add_argument("out")
    parser.add_argument("--config", default=None, help="a run config YAML (default: presets)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--cores", type=int, default=2, help="CPUs per worker job")
    parser.add_argument("--memory", default="4GB", help="memory per worker job")
    parser.add_argument("--walltime", default="00:30:00")
    parser.add_argument("--queue", default=None, help="SLURM partition (default: the default)")
    parser.add_argument("--min-jobs", type=int, default=1)
    parser.add_argument("--max-jobs", type=int, default=1)
    parser.add_argument("--gpu", action="store_true", help="one GPU per job; infer asks for it")
    parser.add_argument("--local-directory", default=None, help="workers' scratch folder")
    parser.add_argument("--log-directory", default=None, help="where the jobs' logs go")
    parser.add_argument("--worker-timeout-s", type=float, default=300,
                        help="how long to wait for the first worker job to start")
    args = parser.parse_args(argv)

    from dask.distributed import Client

    from pipeline.config import load_run_config
    from pipeline.runner import run_pipeline

    settings = list(args.set) + (["cluster.use_gpu=true"] if args.gpu else [])
    config = load_run_config(args.config, settings)
    with slurm_cluster(args) as cluster:
        cluster.adapt(minimum_jobs=args.min_jobs, maximum_jobs=args.max_jobs)
        with Client(cluster) as client:
            client.wait_for_workers(1, timeout=args.worker_timeout_s)   # a job is running
            summary = run_pipeline(args.scene, args.out, config, client=client)
    print(f"{summary.num_views} views, {summary.num_tiles} tiles, {summary.num_points:,} points, "
          f"{summary.elapsed_s:.1f} s on {summary.scheduler}: "
          f"{'complete' if summary.complete else 'incomplete'}")
    return summary.exit_status


if __name__ == "__main__":
    sys.exit(main())
