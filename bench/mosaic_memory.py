"""Peak memory and time of the DSM and orthophoto mosaics against the raster's size: flat means
they write window by window.

Run: ``nice -n 10 .venv/bin/python bench/mosaic_memory.py [--cells 10000 40000]
[--tile-cells 2500] [--memory-mb 512] [--work /tmp/d2hc_mosaic_memory] [--keep]``

For each size a synthetic tile set of a ``cells`` x ``cells`` raster is written in the layout
of the dsm and ortho tile tasks (``OUT/rasters/<stage>/<tile>.npz`` with ``row``, ``col`` and
the DSM's ``heights`` float32 / ``counts`` int32 or the orthophoto's ``rgba`` (h, w, 4) uint8 /
``num_views`` uint16, tiles of ``tile-cells``): smooth heights with roofs in steps of 1/64 m,
isolated missing cells and 5 x 5 holes (filled) and 100 x 100 ones (left nodata), colours
from smooth functions, all repeating every 2500 cells (so alike tiles are computed once). The
blocks are deflated npz (zlib level 1; the tasks write them uncompressed, the mosaic reads
either) so that the set stays small on disk. Then a fresh
process runs the stage's own mosaic (``write_dsm_mosaic`` / ``write_ortho_mosaic`` with
``cluster.mosaic_memory_mb`` = ``memory-mb``) and reports its peak resident set (``VmHWM``,
the whole process: Python, numpy, GDAL included) and the rise over the resident set once the
code is imported, seconds and the sizes of what it wrote. Each product's files are deleted
before the next (``--keep`` keeps the last).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags  # noqa: E402

CELL_M = 0.05
PRODUCTS = ("dsm", "ortho")


def _status_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0        # kB
    raise RuntimeError(f"/proc/self/status has no {field}")


PERIOD = 2500
"""Every pattern repeats every PERIOD cells, so tiles of a divisor of it are all alike and are
computed once (the mosaic reads each tile's file all the same)."""


def _heights(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(h, w) float32 heights of raster rows ``rows`` (h, 1) and columns ``cols`` (1, w)."""
    z = 20.0 + 5.0 * np.sin(cols * (2 * np.pi / 500)) * np.cos(rows * (2 * np.pi / 625))
    z = z + 8.0 * (((cols // 100) % 5 == 0) & ((rows // 125) % 4 == 0))
    z = np.round(z * 64.0) / 64.0
    holes = (((cols % 250) * 7 + (rows % 250) * 13) % 97 == 0) \
        | ((cols % 250 < 5) & (rows % 250 < 5)) | ((cols % PERIOD < 100) & (rows % PERIOD < 100))
    return np.where(holes, np.nan, z).astype(np.float32)


def _block(product: str, r0: int, c0: int, height: int, width: int) -> dict[str, np.ndarray]:
    rows = np.arange(r0, r0 + height)[:, None]
    cols = np.arange(c0, c0 + width)[None, :]
    if product == "dsm":
        heights = _heights(rows, cols)
        return {"heights": heights, "counts": np.where(np.isnan(heights), 0, 3).astype(np.int32)}
    rgba = np.empty((height, width, 4), np.uint8)
    for band, (period, phase) in enumerate(((500, 0.0), (625, 1.0), (1250, 2.0))):
        rgba[..., band] = np.round(128 + 100 * np.sin(cols * (2 * np.pi / period) + phase)
                                   * np.cos(rows * (2 * np.pi / period))) // 4 * 4
    seen = ~((cols % PERIOD < 100) & (rows % PERIOD < 100))
    rgba[..., 3] = np.where(seen, 255, 0)
    rgba[~seen] = 0
    num_views = np.where(seen, 1 + (cols // 625 + rows // 625) % 4, 0).astype(np.uint16)
    return {"rgba": rgba, "num_views": num_views}


def _save_block(path: Path, **arrays) -> None:
    """``np.savez_compressed`` at zlib level 1 (the same members, quicker to write)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(array))


def write_tile_set(out: Path, product: str, cells: int, tile_cells: int) -> list[Path]:
    """The tile blocks of a ``cells`` x ``cells`` raster for ``product`` under ``out``."""
    if PERIOD % tile_cells:
        raise ValueError(f"--tile-cells must divide {PERIOD}, got {tile_cells}")
    folder = out / "rasters" / product
    folder.mkdir(parents=True, exist_ok=True)
    alike: dict[tuple[int, int, int, int], dict] = {}
    paths = []
    for r0 in range(0, cells, tile_cells):
        for c0 in range(0, cells, tile_cells):
            h, w = min(tile_cells, cells - r0), min(tile_cells, cells - c0)
            key = (r0 % PERIOD, c0 % PERIOD, h, w)
            if key not in alike:
                alike[key] = _block(product, r0, c0, h, w)
            path = folder / f"t_{r0 // tile_cells:03d}_{c0 // tile_cells:03d}.npz"
            _save_block(path, row=np.int64(r0), col=np.int64(c0), **alike[key])
            paths.append(path)
    return paths


def run_mosaic(out: Path, product: str, cells: int, memory_mb: int) -> dict:
    """In this (fresh) process: the product's mosaic from the tile set under ``out``."""
    from pipeline.io.raster_blocks import TileBlocks
    from pipeline.run_folder import raster_products
    from pipeline.stages.dsm import write_dsm_mosaic
    from pipeline.stages.ortho import write_ortho_mosaic
    from pipeline.stages.rasters import MosaicBudget
    from tiling.raster import RasterGrid

    raster = RasterGrid(CELL_M, 0, cells, cells, cells)
    budget = MosaicBudget(memory_mb)
    paths = sorted((out / "rasters" / product).glob("*.npz"))
    Path("/proc/self/clear_refs").write_text("5")
    base = _status_mib("VmRSS")
    start = time.perf_counter()
    if product == "dsm":
        blocks = TileBlocks(paths, {"heights": (np.nan, np.float32, ())}, budget.block_cache_bytes)
        write_dsm_mosaic(tuple(raster_products(out, "dsm")), blocks, raster, 64, "EPSG:32632", {"D2HC_PRODUCT": "dsm"}, budget)
        files = ("dsm.tif", "dsm_hillshade.png", "rasters/dsm_filled.npy")
    else:
        blocks = TileBlocks(paths, {"rgba": (0, np.uint8, (4,)), "num_views": (0, np.uint16, ())},
                            budget.block_cache_bytes)
        write_ortho_mosaic(tuple(raster_products(out, "ortho")), blocks, raster, "EPSG:32632", {"D2HC_PRODUCT": "ortho"}, budget)
        files = ("ortho.tif", "ortho.png", "rasters/coverage.npy")
    seconds = time.perf_counter() - start
    peak = _status_mib("VmHWM")
    return {"peak_mib": peak, "rise_mib": peak - base, "seconds": seconds,
            "sizes": {f: (out / f).stat().st_size for f in files}}


def _disk_mib(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2 ** 20


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cells", type=int, nargs="+", default=[10000])
    parser.add_argument("--tile-cells", type=int, default=2500)
    parser.add_argument("--memory-mb", type=int, default=512)
    parser.add_argument("--products", nargs="+", choices=PRODUCTS, default=list(PRODUCTS))
    parser.add_argument("--work", type=Path, default=Path("/tmp/d2hc_mosaic_memory"))
    parser.add_argument("--keep", action="store_true")
    parser.add_argument("--child", nargs=2, metavar=("PRODUCT", "CELLS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(run_mosaic(args.work, args.child[0], int(args.child[1]),
                                    args.memory_mb)))
        return 0
    print(f"cpu: {cpu_flags()}; mosaic_memory_mb {args.memory_mb}; tiles of {args.tile_cells} "
          f"cells")
    print("| cells | product | peak RSS MiB | rise MiB | seconds | tile set MiB | outputs MiB |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for cells in args.cells:
        for product in args.products:
            out = args.work / f"{product}_{cells}"
            shutil.rmtree(out, ignore_errors=True)
            write_tile_set(out, product, cells, args.tile_cells)
            tiles_mib = _disk_mib(out)
            child = subprocess.run([sys.executable, __file__, "--child", product, str(cells),
                                    "--work", str(out), "--memory-mb", str(args.memory_mb)],
                                   check=True, capture_output=True, text=True)
            result = json.loads(child.stdout.strip().splitlines()[-1])
            sizes = ", ".join(f"{name} {size / 2 ** 20:.0f}" for name, size
                              in result["sizes"].items())
            print(f"| {cells} | {product} | {result['peak_mib']:.0f} | {result['rise_mib']:.0f} "
                  f"| {result['seconds']:.1f} | {tiles_mib:.0f} | {sizes} |", flush=True)
            if not args.keep:
                shutil.rmtree(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
