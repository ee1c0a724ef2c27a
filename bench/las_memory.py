"""Peak memory of the LAZ product writer against the point count: flat means it streams.

Run: ``nice -n 10 .venv/bin/python bench/las_memory.py [--sizes 1000000 10000000]
[--chunk-points 1048576] [--suffix .laz] [--work /tmp/d2hc_las_memory] [--keep]``

For each size a synthetic merged PLY in the product's layout (``x y z`` double, ``red green
blue`` uchar, ``c_geo`` float, ``num_consistent`` int, ``view`` int; points over a 2 km square)
is written in parts of at most 1M points (``write_ply``) and merged (``merge_ply_files``, the
merge stage's own streaming code). Then a fresh process converts it with ``ply_to_las`` (a
local-to-UTM affine ``to_product``, EPSG:32632, as ``d2hc run`` does with a CRS) and reports
its peak resident set (``VmHWM`` of /proc/self/status, reset through /proc/self/clear_refs once
numpy, laspy, lazrs, pyproj and the product code are imported) minus the resident set at that
reset; also seconds and output size. Printed per size, then the ratio of the largest size's
peak to the smallest's (about 1 when memory does not grow with the point count).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

PART_POINTS = 1_000_000
UTM_ORIGIN = np.array([500000.0, 5000000.0, 300.0])


def _status_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0        # kB
    raise RuntimeError(f"/proc/self/status has no {field}")


def write_synthetic_ply(path: Path, count: int, seed: int = 0) -> None:
    """A merged PLY of ``count`` points, written in parts of PART_POINTS then merged."""
    from pipeline.io.ply import PlyCloud, write_ply
    from pipeline.io.ply_merge import merge_ply_files

    parts = []
    rng = np.random.default_rng(seed)
    for start in range(0, count, PART_POINTS):
        n = min(PART_POINTS, count - start)
        xy = rng.uniform(-1000.0, 1000.0, (n, 2))
        z = 20.0 * np.sin(xy[:, :1] / 50.0) + rng.normal(0.0, 0.05, (n, 1))
        cloud = PlyCloud(points=np.hstack([xy, z]),
                         colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
                         attributes={"c_geo": rng.random(n, dtype=np.float32),
                                     "num_consistent": rng.integers(2, 20, n, dtype=np.int32),
                                     "view": rng.integers(0, 5000, n, dtype=np.int32)})
        parts.append(path.with_name(f"{path.stem}.part{len(parts)}.ply"))
        write_ply(parts[-1], cloud)
    merge_ply_files(parts, path)
    for part in parts:
        part.unlink()


def convert_child(ply: Path, out: Path, chunk_points: int) -> None:
    """In this fresh process: convert ``ply`` and print one JSON line of measurements."""
    import laspy  # noqa: F401  (imported before the baseline, like everything the run needs)
    import lazrs  # noqa: F401
    import pyproj

    from pipeline.io.las import ply_to_las

    crs = pyproj.CRS.from_epsg(32632).to_wkt()
    angle = np.deg2rad(12.0)
    utm_from_local = np.array([[np.cos(angle), -np.sin(angle), 0.0],
                               [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])

    def to_product(points: np.ndarray) -> np.ndarray:
        return points @ utm_from_local.T + UTM_ORIGIN

    try:
        Path("/proc/self/clear_refs").write_text("5")          # VmHWM := VmRSS
        reset = True
    except OSError:
        reset = False
    baseline = _status_mib("VmRSS") if reset else _status_mib("VmHWM")
    start = time.perf_counter()
    count = ply_to_las(ply, out, to_product=to_product, crs_wkt=crs, chunk_points=chunk_points)
    seconds = time.perf_counter() - start
    print(json.dumps({"points": count, "seconds": seconds, "baseline_mib": baseline,
                      "peak_above_baseline_mib": _status_mib("VmHWM") - baseline,
                      "hwm_reset": reset, "ply_bytes": ply.stat().st_size,
                      "out_bytes": out.stat().st_size}))


def measure(count: int, work: Path, chunk_points: int, suffix: str) -> dict:
    ply = work / f"merged_{count}.ply"
    if not ply.exists():
        write_synthetic_ply(ply, count)
    out = work / f"merged_{count}{suffix}"
    result = subprocess.run([sys.executable, __file__, "--convert-child", str(ply), str(out),
                             "--chunk-points", str(chunk_points)],
                            check=True, capture_output=True, text=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    parser.add_argument("--chunk-points", type=int, default=1 << 20)
    parser.add_argument("--suffix", choices=[".laz", ".las"], default=".laz")
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_las_memory"))
    parser.add_argument("--keep", action="store_true", help="keep the PLY and LAZ files")
    parser.add_argument("--convert-child", nargs=2, type=Path, metavar=("PLY", "OUT"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.convert_child:
        return convert_child(*args.convert_child, args.chunk_points)

    args.work.mkdir(parents=True, exist_ok=True)
    print(f"ply_to_las -> {args.suffix}, chunk_points={args.chunk_points}; peak RSS above the "
          "resident set after imports, in a fresh process per size")
    print(f"{'points':>12} {'peak MiB':>9} {'base MiB':>9} {'seconds':>8} {'PLY MB':>8} "
          f"{'out MB':>8} {'B/point':>8}")
    rows = []
    try:
        for count in args.sizes:
            row = measure(count, args.work, args.chunk_points, args.suffix)
            rows.append(row)
            print(f"{row['points']:>12,} {row['peak_above_baseline_mib']:>9.1f} "
                  f"{row['baseline_mib']:>9.1f} {row['seconds']:>8.2f} "
                  f"{row['ply_bytes'] / 1e6:>8.1f} {row['out_bytes'] / 1e6:>8.1f} "
                  f"{row['out_bytes'] / max(row['points'], 1):>8.2f}", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(args.work, ignore_errors=True)
    if len(rows) > 1:
        small = min(rows, key=lambda r: r["points"])
        large = max(rows, key=lambda r: r["points"])
        print(f"peak ratio {large['points']:,} / {small['points']:,} points: "
              f"{large['peak_above_baseline_mib'] / small['peak_above_baseline_mib']:.2f} "
              f"(points x{large['points'] / small['points']:.0f})")
    if rows and not rows[0]["hwm_reset"]:
        print("note: /proc/self/clear_refs was not writable; baselines are VmHWM after imports")


if __name__ == "__main__":
    main()
