"""Fault drill at scale: worker processes SIGKILLed all through a run, the whole run SIGKILLed
once mid-fuse and resumed; the outputs must equal an undisturbed run's, byte for byte.

Run: ``.venv/bin/python bench/chaos.py [--views 300] [--size 160x120] [--depths 48]
[--workers 3] [--kills 15] [--every 30] [--tiles 24] [--seed 7] [--work /tmp/d2hc_chaos]``

A synthetic survey (``pipeline.synth``, plane-sweep estimator, so the drill takes minutes) is
reconstructed twice by ``d2hc run`` on a LocalCluster of ``--workers`` worker processes:

1. undisturbed, timed;
2. disturbed: a watcher in this process counts the done markers the run writes and, every
   ``--every`` new ones in the infer and filter stages (every ``--every // 10`` in fuse, which
   has far fewer keys), SIGKILLs a random worker process of the run (the nanny starts a new
   one; Dask reruns its tasks). Once half the tiles are fused, it SIGKILLs the whole run: the
   driver and every worker, as a crash or an out-of-memory kill would. Then it starts the same
   command again, which resumes, with kills going on. A run that ends incomplete (a task killed
   on too many workers) is started again too, and counted. The drill passes with at least
   ``--kills`` worker kills.

Afterwards it checks, and prints as a table: every chunk file of every per-view array is
byte-equal to the undisturbed run's; the merged PLY has the same point count and bytes; every
chunk passes its crc32c; and no done marker seen during the drill was rewritten later (nothing
with a valid marker was recomputed). It prints the wall-time overhead of the disturbed run.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

from pipeline.io.ply_merge import read_ply_header
from pipeline.run_folder import read_tile_plan
from pipeline.stages.registry import REGISTRY
from pipeline.store import CorruptChunkError, RunStore
from pipeline.synth import synthesize_scene

STAGES = ("infer", "filter", "fuse")


def run_command(scene: Path, out: Path, args) -> list[str]:
    settings = ["model.estimator=planesweep", f"model.depth.num_depths={args.depths}",
                "model.torch_threads=1", f"cluster.n_workers={args.workers}",
                "cluster.threads_per_worker=1", "cluster.dashboard_address=null",
                "cluster.task_retries=3", f"tile.target_points_per_tile={args.points_per_tile}"]
    return [sys.executable, "-m", "pipeline.cli", "run", str(scene), str(out), "--no-progress",
            *[a for s in settings for a in ("--set", s)]]


def worker_processes(driver: psutil.Process) -> list[psutil.Process]:
    """The LocalCluster's worker processes: the driver's children that multiprocessing spawned
    (not its resource tracker)."""
    try:
        children = driver.children(recursive=True)
    except psutil.NoSuchProcess:
        return []
    found = []
    for child in children:
        try:
            if "spawn_main" in " ".join(child.cmdline()):
                found.append(child)
        except psutil.NoSuchProcess:
            pass
    return found


class Watcher:
    """Polls ``OUT/done/<stage>/``: remembers every marker's bytes the first time it is seen,
    kills workers on schedule, and kills the whole run once half the tiles are fused."""

    def __init__(self, out: Path, args, rng: random.Random):
        self.out, self.args, self.rng = out, args, rng
        self.seen: dict[Path, bytes] = {}
        self.kills = {stage: 0 for stage in STAGES}
        self.since_kill = {stage: 0 for stage in STAGES}
        self.run_killed = False
        self.num_tiles = None

    def total_kills(self) -> int:
        return sum(self.kills.values())

    def _scan(self) -> dict[str, int]:
        new = {stage: 0 for stage in STAGES}
        for stage in STAGES:
            folder = self.out / "done" / stage
            if not folder.is_dir():
                continue
            for marker in folder.glob("*.json"):
                if marker not in self.seen:
                    try:
                        self.seen[marker] = marker.read_bytes()
                    except FileNotFoundError:
                        continue
                    new[stage] += 1
        return new

    def watch(self, proc: subprocess.Popen) -> None:
        driver = psutil.Process(proc.pid)
        while proc.poll() is None:
            new = self._scan()
            for stage in STAGES:
                self.since_kill[stage] += new[stage]
                every = self.args.every if stage != "fuse" else max(1, self.args.every // 10)
                if self.since_kill[stage] >= every and self._kill_a_worker(driver):
                    self.kills[stage] += 1
                    self.since_kill[stage] = 0
            if not self.run_killed and self._half_fused():
                os.killpg(proc.pid, signal.SIGKILL)       # driver and all its workers at once
                self.run_killed = True
            time.sleep(0.02)
        self._scan()

    def _kill_a_worker(self, driver: psutil.Process) -> bool:
        workers = worker_processes(driver)
        if not workers:
            return False
        try:
            self.rng.choice(workers).send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            return False
        return True

    def _half_fused(self) -> bool:
        if self.num_tiles is None:
            try:
                plan = read_tile_plan(self.out)
            except (OSError, ValueError, KeyError):
                return False
            if plan is None:
                return False
            self.num_tiles = len(plan.tiles)
        fused = sum(1 for m in self.seen if m.parent.name == "fuse")
        return fused >= max(1, self.num_tiles // 2)


def chunk_files(out: Path) -> dict[str, bytes]:
    """Every chunk file of the run's zarr store (paths with a ``c`` part), by path."""
    root = out / "store.zarr"
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and "c" in p.relative_to(root).parts}


def bad_checksums(out: Path) -> int:
    store = RunStore.open(out, REGISTRY)
    bad = 0
    for spec in REGISTRY.arrays:
        for view in range(store.shape[0]):
            try:
                store.read(spec.name, view)
            except CorruptChunkError:
                bad += 1
    return bad


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=300)
    parser.add_argument("--size", default="160x120")
    parser.add_argument("--depths", type=int, default=48)
    parser.add_argument("--workers", type=int, default=3)
    parser.add_argument("--kills", type=int, default=15, help="worker kills needed to pass")
    parser.add_argument("--every", type=int, default=30, help="done keys between worker kills")
    parser.add_argument("--tiles", type=int, default=24, help="about this many tiles")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_chaos"))
    args = parser.parse_args()
    width, height = (int(x) for x in args.size.split("x"))
    args.work.mkdir(parents=True, exist_ok=True)
    scene = args.work / "scene"
    if not (scene / "synth_meta.json").exists():
        clock = time.perf_counter()
        synthesize_scene(scene, args.views, size=(width, height), seed=args.seed)
        print(f"synthesized {args.views} views of {args.size} in {time.perf_counter() - clock:.0f} s")
    # tiles: about --tiles of them, from the points a view keeps (about 60% of its pixels)
    args.points_per_tile = max(1000, int(0.6 * width * height * args.views / args.tiles))

    calm, chaos = args.work / "undisturbed", args.work / "disturbed"
    for folder in (calm, chaos):
        shutil.rmtree(folder, ignore_errors=True)
    clock = time.perf_counter()
    subprocess.run(run_command(scene, calm, args), check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    calm_s = time.perf_counter() - clock
    print(f"undisturbed run: {calm_s:.1f} s")

    rng = random.Random(args.seed)
    watcher = Watcher(chaos, args, rng)
    starts, incomplete_ends = 0, 0
    clock = time.perf_counter()
    while True:
        starts += 1
        proc = subprocess.Popen(run_command(scene, chaos, args), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        thread = threading.Thread(target=watcher.watch, args=(proc,))
        thread.start()
        code = proc.wait()
        thread.join()
        if code == 0:
            break
        if code == 3:
            incomplete_ends += 1
        if starts > 10:
            raise SystemExit(f"the disturbed run did not complete after {starts} starts "
                             f"(last exit status {code})")
    chaos_s = time.perf_counter() - clock

    # --- compare -------------------------------------------------------------------------------
    a, b = chunk_files(calm), chunk_files(chaos)
    equal_chunks = sum(1 for k in a if b.get(k) == a[k])
    merged_a, merged_b = calm / "merged.ply", chaos / "merged.ply"
    count_a, count_b = read_ply_header(merged_a).count, read_ply_header(merged_b).count
    same_cloud = merged_a.read_bytes() == merged_b.read_bytes()
    rewritten = sum(1 for marker, data in watcher.seen.items()
                    if not marker.exists() or marker.read_bytes() != data)
    bad = bad_checksums(chaos)

    rows = [
        ("views / tiles", f"{args.views} / {watcher.num_tiles}"),
        ("worker processes", f"{args.workers}"),
        ("worker kills (infer / filter / fuse)",
         f"{watcher.total_kills()} ({watcher.kills['infer']} / {watcher.kills['filter']} / "
         f"{watcher.kills['fuse']})"),
        ("whole-run kills mid-fuse", f"{int(watcher.run_killed)}"),
        ("starts of the disturbed run (resumes)", f"{starts} ({starts - 1})"),
        ("runs that ended incomplete and were rerun", f"{incomplete_ends}"),
        ("chunk files byte-equal", f"{equal_chunks} / {len(a)} (disturbed has {len(b)})"),
        ("chunks failing their crc32c", f"{bad}"),
        ("merged points (undisturbed / disturbed)", f"{count_a:,} / {count_b:,}"),
        ("merged PLY byte-equal", f"{same_cloud} ({merged_a.stat().st_size:,} bytes)"),
        ("done markers seen, rewritten later", f"{len(watcher.seen)}, {rewritten}"),
        ("wall s undisturbed / disturbed", f"{calm_s:.1f} / {chaos_s:.1f}"),
        ("overhead of the kills", f"{chaos_s / calm_s - 1:+.0%}"),
    ]
    print("| drill | result |\n| --- | --- |")
    for name, value in rows:
        print(f"| {name} | {value} |")
    ok = (equal_chunks == len(a) == len(b) and same_cloud and count_a == count_b and bad == 0
          and rewritten == 0 and watcher.run_killed and watcher.total_kills() >= args.kills)
    print("PASS" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
