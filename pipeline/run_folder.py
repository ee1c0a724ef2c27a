"""The run folder ``OUT`` of ``d2hc run``: the name of every file in it and the readers of them.

Layout::

    OUT/store.zarr, done/, failures/  the run store (its own layout: ``pipeline.store``)
    OUT/config.yaml                   the resolved config of the last run
    OUT/run.json                      the driver's state: state, pid, host, times, task slots
    OUT/tasks.jsonl                   one finished task's report per line
    OUT/work/                         scene files the readers made (undistorted images)
    OUT/tiles.json                    the tile plan (``TilePlan``)
    OUT/tiles/<id>.ply, <id>.keys.npy a fused tile and its points' merge keys
    OUT/merged.ply, merged.laz        the merged cloud (named by ``merge.file_name``)
    OUT/rasters/<stage>/<id>.npz      a tile's block of the DSM or orthophoto raster
    OUT/rasters/dsm_filled.npy, ortho_gains.npy, coverage.npy
    OUT/dsm.tif, dsm_hillshade.png, ortho.tif, ortho.png
    OUT/report.html, report_files/    the run report and its images
    OUT/eval.json                     quality figures (``d2hc demo``, ``d2hc eval --write``)

``OUT`` may be a local folder or a URL on object storage (``pipeline.run_location``); the
``*_name`` helpers name files relative to it, the ``*_path`` ones give local paths.

The writers stay with the code that writes a file (the driver: run.json, tasks.jsonl and
config.yaml; each stage its outputs), except the tile plan's, which is one line beside its
format. This module imports nothing from ``pipeline.runner`` or ``pipeline.report``: the
runner writes the folder, and the report and ``d2hc status`` read it through here.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path

from tiling import TileGrid
from tiling.raster import RasterGrid

from pipeline.run_location import run_location

CONFIG_FILE = "config.yaml"
RUN_STATE_FILE = "run.json"
TASK_LOG_FILE = "tasks.jsonl"
"""``OUT/tasks.jsonl``: one ``TaskReport`` per line as JSON (its fields plus
``run_started_unix``), appended by the driver as tasks finish; the report's timeline."""
WORK_DIR = "work"
TILE_PLAN_FILE = "tiles.json"
TILE_DIR = "tiles"
RASTER_DIR = "rasters"
DSM_FILE, DSM_PREVIEW, DSM_FILLED = "dsm.tif", "dsm_hillshade.png", "dsm_filled.npy"
ORTHO_FILE, ORTHO_PREVIEW, COVERAGE = "ortho.tif", "ortho.png", "coverage.npy"
ORTHO_GAINS = "ortho_gains.npy"
COVERAGE_FILE = f"{RASTER_DIR}/{COVERAGE}"
"""The orthophoto's coverage raster, relative to OUT."""
REPORT_FILE = "report.html"
REPORT_FILES_DIR = "report_files"
EVAL_FILE = "eval.json"


# --- names and paths -----------------------------------------------------------------------------
def tile_name(tile_id: str) -> str:
    """Where the fuse stage writes the PLY of tile ``tile_id`` (relative to OUT)."""
    return f"{TILE_DIR}/{tile_id}.ply"


def tile_keys_name(tile_id: str) -> str:
    """The (N,) int64 merge keys of tile ``tile_id``'s points (``.npy``, written by fuse)."""
    return f"{TILE_DIR}/{tile_id}.keys.npy"


def block_name(stage: str, tile_id: str) -> str:
    """The block of tile ``tile_id`` of the raster of ``stage`` ("dsm" or "ortho")."""
    return f"{RASTER_DIR}/{stage}/{tile_id}.npz"


def raster_product_names(stage: str) -> list[str]:
    """The files the mosaic of ``stage`` ("dsm" or "ortho") writes, relative to OUT."""
    if stage == "dsm":
        return [DSM_FILE, DSM_PREVIEW, f"{RASTER_DIR}/{DSM_FILLED}"]
    return [ORTHO_FILE, ORTHO_PREVIEW, f"{RASTER_DIR}/{COVERAGE}"]


def tile_plan_path(out: str | os.PathLike) -> Path:
    return Path(out) / TILE_PLAN_FILE


def tile_path(out: str | os.PathLike, tile_id: str) -> Path:
    """The PLY of tile ``tile_id`` in the local run folder ``out``."""
    return Path(out) / tile_name(tile_id)


def tile_keys_path(out: str | os.PathLike, tile_id: str) -> Path:
    return Path(out) / tile_keys_name(tile_id)


def block_path(out: str | os.PathLike, stage: str, tile_id: str) -> Path:
    return Path(out) / block_name(stage, tile_id)


def raster_products(out: str | os.PathLike, stage: str) -> list[Path]:
    """The files the mosaic of ``stage`` writes in the local run folder ``out``."""
    return [Path(out) / name for name in raster_product_names(stage)]


def work_folder(out: str | os.PathLike) -> Path:
    """Where the scene readers put the files they make (undistorted images): ``OUT/work`` for a
    local run folder; for one on object storage a local folder named after its URL, which each
    worker makes for itself."""
    location = run_location(out)
    if location.is_local:
        return location.local_path(WORK_DIR)
    digest = hashlib.sha256(location.url.encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"d2hc-work-{digest}"


# --- the driver's state --------------------------------------------------------------------------
def read_run_state(out: str | os.PathLike) -> dict | None:
    """``OUT/run.json`` (state, pid, host, times), or None before the first run."""
    location = run_location(out)
    try:
        return json.loads(location.read_bytes(RUN_STATE_FILE))
    except (FileNotFoundError, NotADirectoryError):
        return None
    except ValueError as exc:
        raise ValueError(f"{location.display(RUN_STATE_FILE)}: unreadable run state ({exc})"
                         ) from exc


def driver_alive(state: dict | None) -> bool:
    """True when ``state`` says running and its driver process still exists on this host."""
    if not state or state.get("state") != "running" or state.get("host") != socket.gethostname():
        return False
    try:
        os.kill(int(state["pid"]), 0)
    except (ProcessLookupError, ValueError, KeyError):
        return False
    except PermissionError:
        return True
    return True


# --- the tile plan -------------------------------------------------------------------------------
TILE_PLAN_FORMAT = 1


@dataclass(frozen=True)
class TileEntry:
    """One tile to fuse: flat ``index`` in the grid, printable ``id``, the views it reads
    (ascending) and the points those views hold in all (an upper bound on the tile's points)."""

    index: int
    id: str
    views: tuple[int, ...]
    view_points: int


@dataclass(frozen=True, eq=False)
class TilePlan:
    """The tile stage's result (``OUT/tiles.json``, written once, atomically): the grid (None
    when no view kept a point), the tiles to fuse, the views the plan was made of, and the
    raster of the DSM and orthophoto (None when they are off): a grid in product coordinates
    whose cell edges the tile edges lie on. Tiles whose halo no view's points reach are left
    out: they would be empty."""

    grid: TileGrid | None
    tiles: tuple[TileEntry, ...]
    views: tuple[int, ...]
    num_points: int
    raster: RasterGrid | None = None
    gsd_m: float | None = None
    """The views' median ground sample distance (with the raster; what its cell was made of)."""

    def to_dict(self) -> dict:
        return {"format": TILE_PLAN_FORMAT,
                "grid": None if self.grid is None else self.grid.to_dict(),
                "views": list(self.views), "num_points": self.num_points,
                "tiles": [{"index": t.index, "id": t.id, "views": list(t.views),
                           "view_points": t.view_points} for t in self.tiles],
                "raster": None if self.raster is None else self.raster.to_dict(),
                "gsd_m": self.gsd_m}

    @classmethod
    def from_dict(cls, data: dict) -> "TilePlan":
        if data.get("format") != TILE_PLAN_FORMAT:
            raise ValueError(f"tile plan: format {data.get('format')!r}, "
                             f"expected {TILE_PLAN_FORMAT}")
        grid = None if data["grid"] is None else TileGrid.from_dict(data["grid"])
        tiles = tuple(TileEntry(int(t["index"]), str(t["id"]), tuple(int(v) for v in t["views"]),
                                int(t["view_points"])) for t in data["tiles"])
        raster = None if data.get("raster") is None else RasterGrid.from_dict(data["raster"])
        return cls(grid, tiles, tuple(int(v) for v in data["views"]), int(data["num_points"]),
                   raster, data.get("gsd_m"))


def write_tile_plan(out: str | os.PathLike, plan: TilePlan) -> None:
    """Write ``OUT/tiles.json`` whole (a temporary file and a rename, or one upload)."""
    run_location(out).write_text(TILE_PLAN_FILE, json.dumps(plan.to_dict()))


def read_tile_plan(out: str | os.PathLike) -> TilePlan | None:
    """The tile plan of run folder ``out``, or None when the tile stage has not written one."""
    location = run_location(out)
    path = location.display(TILE_PLAN_FILE)
    try:
        text = location.read_bytes(TILE_PLAN_FILE)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        return None
    try:
        return TilePlan.from_dict(json.loads(text))
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: unreadable tile plan ({exc}); rerun with --restart-from "
                         "tile") from exc
