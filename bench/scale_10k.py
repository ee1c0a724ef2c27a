"""Benchmark the orchestration of ``d2hc run`` at thousands of views, and a kill + resume.

For each size N (a ``bench/grid_survey.py`` survey of tiny views, so that the tasks' own
compute is small and the driver and scheduler are what grows), in one invocation:

1. An undisturbed run: ``d2hc run --scheduler`` in a process of its own, against a scheduler
   process and ``--workers`` single-threaded worker processes started here (so the driver's
   and the scheduler's memory are measured apart: the VmHWM of each process; the workers
   started with ``--preload pipeline.worker_preload``, as the README's cluster recipes say,
   unless ``--no-preload``). The driver's own time by activity (plan, submit, verify, ...)
   is what it writes into ``OUT/run.json``.
   Overhead share = 1 - (sum of the task seconds in ``OUT/tasks.jsonl``) / (task slots x the
   run's wall time): everything but the tasks' own compute, idle slots at phase tails included
   (``idle_breakdown`` says where they fall).
   Beside it, the CPU seconds of each role's processes (driver, scheduler, workers: the nannies
   and their worker processes), sampled while the run goes on: on a machine where the
   scheduler and the driver share the workers' cores, their CPU is taken from the task slots.
2. The same run killed half way through the filter stage (SIGKILL of the process groups of
   the driver, the scheduler and the workers at once), then resumed on a fresh cluster; the merged cloud must be
   byte-identical to the undisturbed run's. Resume verification share = the driver's
   "verify_plan" + "verify" seconds (the listing and the read-back) / the resumed run's wall
   time.

Times on a shared machine are noisy: compare ratios from one invocation.

Usage: python bench/scale_10k.py --views 1000 3000 10000 [--size 32x24] [--workers 2]
       [--work /tmp/d2hc_scale10k] [--keep] [--no-kill] [--no-preload]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))

from grid_survey import write_grid_survey  # noqa: E402
from machine import cpu_flags  # noqa: E402

SETTINGS = ("model.estimator=planesweep", "model.depth.num_depths=8", "model.num_source_views=2",
            "model.torch_threads=1", "filter.num_neighbors=4",
            "tile.target_points_per_tile=200000", "dsm.enabled=false", "ortho.enabled=false")


def vm_hwm_mb(pid: int) -> float:
    """Peak resident memory (VmHWM) of process ``pid``, MiB (NaN when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class CpuMeter:
    """CPU seconds (user + system) of process trees by role, sampled every ``period`` s on a
    thread until ``stop``: a process's last sample counts, so a tree's children that finish
    between samples are missed by at most one period of their CPU."""

    def __init__(self, roots: dict[str, list[int]], period: float = 0.5):
        self.roots, self.period = roots, period
        self.last: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        for role, pids in self.roots.items():
            for pid in pids:
                with contextlib.suppress(psutil.Error):
                    root = psutil.Process(pid)
                    for proc in [root, *root.children(recursive=True)]:
                        with contextlib.suppress(psutil.Error):
                            times = proc.cpu_times()
                            self.last[proc.pid] = (role, times.user + times.system)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self._sample()

    def stop(self) -> dict[str, float]:
        """{role: CPU seconds} so far; the sampling ends."""
        self._sample()
        self._stop.set()
        self._thread.join()
        totals = {role: 0.0 for role in self.roots}
        for role, seconds in self.last.values():
            totals[role] += seconds
        return totals


class Cluster:
    """A scheduler and ``workers`` worker processes (each nanny and its worker a process group of
    their own); ``kill`` SIGKILLs every group at once, the driver's too."""

    def __init__(self, workers: int, folder: Path, preload: bool = True):
        folder.mkdir(parents=True, exist_ok=True)
        scheduler_file = folder / "scheduler.json"
        scheduler_file.unlink(missing_ok=True)
        bin_dir = Path(sys.executable).parent
        self.scheduler = subprocess.Popen(
            [str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--dashboard-address", ":0", "--scheduler-file", str(scheduler_file)],
            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not scheduler_file.is_file():
            assert time.monotonic() < deadline, "the scheduler did not start in 60 s"
            time.sleep(0.1)
        self.address = json.loads(scheduler_file.read_text())["address"]
        self.workers = [subprocess.Popen(
            [str(bin_dir / "dask"), "worker", self.address, "--nthreads", "1",
             "--no-dashboard", "--memory-limit", "0",
             *(["--preload", "pipeline.worker_preload"] if preload else [])],
            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(workers)]
        self.groups = [self.scheduler.pid] + [w.pid for w in self.workers]
        self.drivers: list[subprocess.Popen] = []
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(workers, timeout=120)

    def driver(self, scene: Path, out: Path) -> subprocess.Popen:
        """``d2hc run SCENE OUT`` on this cluster, a process group that ``kill`` kills too."""
        command = [sys.executable, "-m", "pipeline.cli", "run", str(scene), str(out),
                   "--no-progress", "--scheduler", self.address]
        for s in SETTINGS:
            command += ["--set", s]
        proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        self.groups.append(proc.pid)
        self.drivers.append(proc)
        return proc

    def kill(self) -> None:
        """SIGKILL every group (driver, scheduler, workers) and wait until they are gone."""
        for group in self.groups:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(group, signal.SIGKILL)
        for p in [self.scheduler, *self.workers, *self.drivers]:
            p.wait()        # reaped: a zombie driver would hold the run folder
        deadline = time.monotonic() + 10
        for group in self.groups:
            while time.monotonic() < deadline:
                try:
                    os.killpg(group, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.05)


def task_seconds(out: Path, since: float) -> float:
    """Sum of the task seconds ``OUT/tasks.jsonl`` logged for runs started at ``since`` or later."""
    total = 0.0
    for line in (out / "tasks.jsonl").read_text().splitlines():
        entry = json.loads(line)
        if entry["run_started_unix"] >= since - 1e-6:
            total += entry["seconds"]
    return total


def idle_breakdown(out: Path, state: dict) -> dict[str, float]:
    """Where the task slots stood idle in the run of ``state`` (``OUT/run.json``), slot-seconds
    summed over the workers that ran its tasks (``OUT/tasks.jsonl``): before each slot's first
    task (the driver's start), between tasks of one stage (dispatch), where a slot waits
    for the next stage (its tasks, and the serial tile, merge and report tasks, running on
    other slots: phase tails), and after each slot's last task."""
    t0, t1 = state["started_unix"], state["finished_unix"]
    by_worker: dict[str, list[tuple[float, float, str]]] = {}
    for line in (out / "tasks.jsonl").read_text().splitlines():
        entry = json.loads(line)
        if entry["run_started_unix"] >= t0 - 1e-6:
            by_worker.setdefault(entry["worker"], []).append(
                (entry["started"] - t0, entry["started"] - t0 + entry["seconds"], entry["stage"]))
    idle = {"start": 0.0, "between_tasks": 0.0, "between_stages": 0.0, "end": 0.0}
    for tasks in by_worker.values():
        tasks.sort()
        idle["start"] += max(tasks[0][0], 0.0)
        for (_, end, stage), (start, _, next_stage) in zip(tasks, tasks[1:]):
            gap = max(start - end, 0.0)
            idle["between_tasks" if stage == next_stage else "between_stages"] += gap
        idle["end"] += max(t1 - t0 - max(end for _, end, _ in tasks), 0.0)
    return idle


def finished_run(proc: subprocess.Popen, out: Path, what: str) -> dict:
    """Wait for the driver; its ``OUT/run.json`` (AssertionError with its stderr on a failure)."""
    _, err = proc.communicate()
    state = json.loads((out / "run.json").read_text())
    assert proc.returncode == 0 and state["state"] == "complete", \
        f"{what}: exit {proc.returncode}, state {state.get('state')}: {err.decode()[-2000:]}"
    return state


def undisturbed(scene: Path, out: Path, workers: int, work: Path, preload: bool) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cluster = Cluster(workers, work / "cluster", preload)
    try:
        before = CpuMeter({"scheduler": [cluster.scheduler.pid],
                           "workers": [w.pid for w in cluster.workers]}).stop()
        proc = cluster.driver(scene, out)
        meter = CpuMeter({"driver": [proc.pid], "scheduler": [cluster.scheduler.pid],
                          "workers": [w.pid for w in cluster.workers]})
        state = finished_run(proc, out, "undisturbed run")
        cpu = meter.stop()
        scheduler_mb = vm_hwm_mb(cluster.scheduler.pid)
    finally:
        cluster.kill()
    cpu = {role: seconds - before.get(role, 0.0) for role, seconds in cpu.items()}
    wall = state["finished_unix"] - state["started_unix"]
    tasks = task_seconds(out, state["started_unix"])
    return {"wall_s": wall, "task_s": tasks, "driver_s": state["driver_s"],
            "driver_rss_mb": state["driver_peak_rss_mb"], "scheduler_rss_mb": scheduler_mb,
            "overhead": 1 - tasks / (workers * wall), "cpu_s": cpu,
            "idle_slot_s": idle_breakdown(out, state)}


def killed_and_resumed(scene: Path, out: Path, views: int, workers: int, work: Path,
                       preload: bool) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    cluster = Cluster(workers, work / "cluster", preload)
    try:
        proc = cluster.driver(scene, out)
        marks = out / "done" / "filter"
        while not (marks.is_dir() and sum(1 for _ in os.scandir(marks)) >= views // 2):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.02)
    finally:
        cluster.kill()
    filtered_at_kill = sum(1 for _ in os.scandir(out / "done" / "filter"))
    cluster = Cluster(workers, work / "cluster", preload)
    try:
        state = finished_run(cluster.driver(scene, out), out, "resumed run")
    finally:
        cluster.kill()
    wall = state["finished_unix"] - state["started_unix"]
    return {"filtered_at_kill": filtered_at_kill, "resume_wall_s": wall,
            "resume_driver_s": state["driver_s"],
            "verify_share": verify_s(state["driver_s"]) / wall,
            "resume_driver_rss_mb": state["driver_peak_rss_mb"]}


def verify_s(driver_s: dict) -> float:
    """The resume check's seconds: its listing (``verify_plan``) and its read-back."""
    return driver_s.get("verify_plan", 0.0) + driver_s.get("verify", 0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, nargs="+", default=[1000, 3000, 10000])
    parser.add_argument("--size", default="32x24")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_scale10k"))
    parser.add_argument("--no-kill", action="store_true", help="skip the kill + resume")
    parser.add_argument("--keep", action="store_true", help="keep the scenes and run folders")
    parser.add_argument("--no-preload", action="store_true",
                        help="workers without --preload pipeline.worker_preload (they import "
                             "torch and the stages when the run's driver connects)")
    args = parser.parse_args()
    width, height = (int(x) for x in args.size.split("x"))
    preload = not args.no_preload
    print(f"CPU: {cpu_flags()}; {os.cpu_count()} cores; {args.workers} workers x 1 thread"
          f"{', preloaded (pipeline.worker_preload)' if preload else ', not preloaded'}; "
          f"views {width}x{height}")
    rows = []
    for views in sorted(args.views):
        scene = args.work / f"grid_{views}_{width}x{height}"
        if not (scene / "pair.txt").is_file():
            clock = time.perf_counter()
            write_grid_survey(scene, views, (width, height))
            print(f"  wrote {views} views in {time.perf_counter() - clock:.1f} s")
        row = {"views": views, "workers": args.workers,
               **undisturbed(scene, args.work / "ref", args.workers, args.work, preload)}
        print(json.dumps(row), flush=True)
        if not args.no_kill:
            row.update(killed_and_resumed(scene, args.work / "resumed", views, args.workers,
                                          args.work, preload))
            row["identical"] = ((args.work / "resumed" / "merged.ply").read_bytes()
                                == (args.work / "ref" / "merged.ply").read_bytes())
        rows.append(row)
        print(json.dumps(row))
        if not args.keep:
            shutil.rmtree(args.work / "resumed", ignore_errors=True)
    print_table(rows)
    if not args.keep:
        shutil.rmtree(args.work, ignore_errors=True)


def print_table(rows: list[dict]) -> None:
    print("| views | wall s | driver RSS MiB | scheduler RSS MiB | plan s | submit s | record s "
          "| overhead | CPU s: driver / scheduler / workers (tasks) | resume wall s | verify s "
          "| verify share | identical |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        d = r["driver_s"]
        resumed = (f"{r['resume_wall_s']:.1f} | {verify_s(r['resume_driver_s']):.2f} | "
                   f"{100 * r['verify_share']:.2f}% | {r['identical']}") if "identical" in r \
            else "- | - | - | -"
        cpu = r["cpu_s"]
        print(f"| {r['views']} | {r['wall_s']:.1f} | {r['driver_rss_mb']:.0f} | "
              f"{r['scheduler_rss_mb']:.0f} | {d.get('plan', 0):.2f} | {d.get('submit', 0):.2f} | "
              f"{d.get('record', 0):.2f} | {100 * r['overhead']:.1f}% | {cpu['driver']:.1f} / "
              f"{cpu['scheduler']:.1f} / {cpu['workers']:.1f} ({r['task_s']:.1f}) | {resumed} |")
    print("\nIdle task slots (slot-s, and share of slots x wall): before the first task | "
          "between tasks of a stage | waiting for the next stage | after the last task")
    for r in rows:
        slots = r["wall_s"] * r["workers"]
        print(f"  {r['views']} views: " + " | ".join(
            f"{k} {v:.1f} ({100 * v / slots:.1f}%)" for k, v in r["idle_slot_s"].items()))
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        print(f"{b['views']} vs {a['views']} views: wall x{b['wall_s'] / a['wall_s']:.2f}, driver RSS "
              f"x{b['driver_rss_mb'] / a['driver_rss_mb']:.2f}, plan "
              f"x{b['driver_s'].get('plan', 0) / max(a['driver_s'].get('plan', 0), 1e-9):.1f}")


if __name__ == "__main__":
    main()
