"""``d2hc sfm``'s copies, features and matching in this process (local) or as Dask batch tasks:
seconds per step on one block of real photos, each path from an empty workspace, and the ratio
of each Dask path to the local one measured in the same run; mapping runs too, to check that
every path registers the same photos.

    python bench/sfm_parallel.py PHOTOS --out /tmp/sfm_parallel [--photos 40] [--size 1600]
        [--paths local dask-2x1 dask-1x2] [--repeats 1]

PHOTOS: e.g. the CC0 survey OpenDroneMap-ja/odm_data_caliterra (nothing of it is committed);
the first ``--photos`` by name are used (``real_survey.block``). ``dask-WxT``: a LocalCluster
of W worker processes with T threads each; its start-up is reported apart (``cluster``).
With ``--repeats`` the paths take turns (local, dask, ..., local, dask, ...) and the table
shows each path's fastest run (the least disturbed on a shared machine), every run is printed
with the load average before it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

from pipeline.config import ClusterSection
from pipeline.commands.sfm import open_sfm_client
from pipeline.sfm import SfmOptions, run_sfm

from machine import cpu_flags
from real_survey import block


def parse_path(text: str) -> tuple[str, ClusterSection | None]:
    """``local`` or ``dask-WxT`` -> (parallel setting, cluster)."""
    if text == "local":
        return "local", None
    try:
        workers, threads = (int(x) for x in text.removeprefix("dask-").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected local or dask-WxT (e.g. dask-2x1), got "
                                         f"{text!r}")
    return "dask", ClusterSection(n_workers=workers, threads_per_worker=threads,
                                  dashboard_address=None)


def measure(photos: Path, workspace: Path, size: int, path: str) -> dict:
    """Seconds per step and the registered photos of one path, from an empty workspace."""
    parallel, cluster = parse_path(path)
    shutil.rmtree(workspace, ignore_errors=True)
    load = os.getloadavg()[0]
    started = time.perf_counter()
    result = run_sfm(photos, workspace, SfmOptions(max_size_px=size, parallel=parallel),
                     cluster=cluster, open_client=open_sfm_client)
    s = dict(result.seconds)
    features = s.get("copies+features", s.get("copies", 0.0) + s.get("features", 0.0))
    return {"path": path, "cluster": s.get("cluster", 0.0), "copies+features": features,
            "copies": s.get("copies"), "load": load,
            "matching": s["matching"], "mapping": s["mapping"],
            "total": time.perf_counter() - started, "registered": sorted(result.registered),
            "photos": result.photos, "points": result.points}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("photos", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--photos", dest="count", type=int, default=40)
    parser.add_argument("--size", type=int, default=1600, help="copies' longest side (px)")
    parser.add_argument("--paths", nargs="+", default=["local", "dask-2x1", "dask-1x2"])
    parser.add_argument("--repeats", type=int, default=1, help="runs of each path, in turns")
    args = parser.parse_args()
    for path in args.paths:
        parse_path(path)                                  # bad names fail before any work

    print(f"cpu flags: {cpu_flags()}")
    folder = block(args.photos, args.count, args.out / "photos")
    runs: dict[str, list[dict]] = {path: [] for path in args.paths}
    for _ in range(args.repeats):
        for path in args.paths:
            r = measure(folder, args.out / f"ws_{path}", args.size, path)
            runs[path].append(r)
            copies = f" (copies {r['copies']:.1f} s)" if r["copies"] is not None else ""
            print(f"{path}: load {r['load']:.1f}; cluster {r['cluster']:.1f} s, copies+features "
                  f"{r['copies+features']:.1f} s{copies}, matching {r['matching']:.1f} s, mapping "
                  f"{r['mapping']:.1f} s, {r['total']:.0f} s in all; "
                  f"{len(r['registered'])}/{r['photos']} registered, {r['points']} points",
                  flush=True)
    rows = [min(found, key=lambda r: r["copies+features"] + r["matching"])
            for found in runs.values()]
    base = next((r for r in rows if r["path"] == "local"), rows[0])
    print(f"\n{args.count} photos, copies at {args.size} px, fastest of {args.repeats}; ratio = "
          f"seconds / {base['path']}'s")
    print("| path | cluster start s | copies+features s | ratio | matching s | ratio | "
          "mapping s | total s | registered | same photos |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['path']} | {r['cluster']:.1f} | {r['copies+features']:.1f} | "
              f"{r['copies+features'] / base['copies+features']:.2f} | {r['matching']:.1f} | "
              f"{r['matching'] / base['matching']:.2f} | {r['mapping']:.1f} | {r['total']:.1f} | "
              f"{len(r['registered'])}/{r['photos']} | "
              f"{'yes' if r['registered'] == base['registered'] else 'NO'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
