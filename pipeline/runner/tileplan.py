"""The tile stage's result: the grid and, per tile, the views it reads (``OUT/tiles.json``).

Written once by the tile stage (atomically), read by the driver to plan the fuse tasks and by
``d2hc status``. Tiles whose halo no view's points reach are left out: they would be empty.
Also where the tile-keyed stages put their files (tile PLYs, raster blocks and products).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from tiling import TileGrid
from tiling.raster import RasterGrid

from pipeline.io.atomic import write_text_atomic

TILE_PLAN_FILE = "tiles.json"
TILE_DIR = "tiles"
FORMAT = 1
# The raster products (pipeline.runner.raster_stages) and their per-tile blocks.
RASTER_DIR = "rasters"
DSM_FILE, DSM_PREVIEW, DSM_FILLED = "dsm.tif", "dsm_hillshade.png", "dsm_filled.npy"
ORTHO_FILE, ORTHO_PREVIEW, COVERAGE = "ortho.tif", "ortho.png", "coverage.npy"
ORTHO_GAINS = "ortho_gains.npy"
REPORT_FILE = "report.html"


def raster_products(out: str | Path, stage: str) -> list[Path]:
    """The files the mosaic of ``stage`` ("dsm" or "ortho") writes in run folder ``out``."""
    out = Path(out)
    if stage == "dsm":
        return [out / DSM_FILE, out / DSM_PREVIEW, out / RASTER_DIR / DSM_FILLED]
    return [out / ORTHO_FILE, out / ORTHO_PREVIEW, out / RASTER_DIR / COVERAGE]


def block_path(out: str, stage: str, tile_id: str) -> Path:
    return Path(out) / RASTER_DIR / stage / f"{tile_id}.npz"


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
    """Grid (None when no view kept a point), tiles to fuse, the views the plan was made of,
    and the raster of the DSM and orthophoto (None when they are off): a grid in product
    coordinates whose cell edges the tile edges lie on."""

    grid: TileGrid | None
    tiles: tuple[TileEntry, ...]
    views: tuple[int, ...]
    num_points: int
    raster: RasterGrid | None = None
    gsd_m: float | None = None
    """The views' median ground sample distance (with the raster; what its cell was made of)."""

    def to_dict(self) -> dict:
        return {"format": FORMAT, "grid": None if self.grid is None else self.grid.to_dict(),
                "views": list(self.views), "num_points": self.num_points,
                "tiles": [{"index": t.index, "id": t.id, "views": list(t.views),
                           "view_points": t.view_points} for t in self.tiles],
                "raster": None if self.raster is None else self.raster.to_dict(),
                "gsd_m": self.gsd_m}

    @classmethod
    def from_dict(cls, data: dict) -> "TilePlan":
        if data.get("format") != FORMAT:
            raise ValueError(f"tile plan: format {data.get('format')!r}, expected {FORMAT}")
        grid = None if data["grid"] is None else TileGrid.from_dict(data["grid"])
        tiles = tuple(TileEntry(int(t["index"]), str(t["id"]), tuple(int(v) for v in t["views"]),
                                int(t["view_points"])) for t in data["tiles"])
        raster = None if data.get("raster") is None else RasterGrid.from_dict(data["raster"])
        return cls(grid, tiles, tuple(int(v) for v in data["views"]), int(data["num_points"]),
                   raster, data.get("gsd_m"))


def tile_plan_path(out: str | os.PathLike) -> Path:
    return Path(out) / TILE_PLAN_FILE


def tile_path(out: str | os.PathLike, tile_id: str) -> Path:
    """Where the fuse stage writes the PLY of tile ``tile_id``."""
    return Path(out) / TILE_DIR / f"{tile_id}.ply"


def tile_keys_path(out: str | os.PathLike, tile_id: str) -> Path:
    """The (N,) int64 merge keys of tile ``tile_id``'s points (``.npy``, written by fuse)."""
    return Path(out) / TILE_DIR / f"{tile_id}.keys.npy"


def write_tile_plan(out: str | os.PathLike, plan: TilePlan) -> None:
    """Write ``OUT/tiles.json`` through a temporary file and a rename."""
    write_text_atomic(tile_plan_path(out), json.dumps(plan.to_dict()))


def read_tile_plan(out: str | os.PathLike) -> TilePlan | None:
    """The tile plan of run folder ``out``, or None when the tile stage has not written one."""
    path = tile_plan_path(out)
    if not path.is_file():
        return None
    try:
        return TilePlan.from_dict(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: unreadable tile plan ({exc}); rerun with --restart-from tile") from exc


MOSAIC_KEY = "mosaic"
"""Key of the dsm and ortho stages' whole-scene raster (their other keys are tile ids)."""
GAINS_KEY = "gains"
"""Key of the ortho stage's exposure gains of the whole scene (before its tiles)."""


def stage_totals(num_views: int, plan: TilePlan | None, config: dict) -> dict[str, int | None]:
    """Keys each stage has when complete (None: not known before the tile stage).

    ``config`` is the run's resolved config as a dict (``RunStore.config``). When on, the dsm
    stage has a key per tile plus the mosaic, the ortho stage also the gains; else none.
    """
    rasters = None if plan is None else (len(plan.tiles) if plan.raster is not None else 0)
    ortho_on = config.get("ortho", {}).get("enabled", True)
    return {"infer": num_views, "filter": num_views, "tile": 1,
            "fuse": None if plan is None else len(plan.tiles), "merge": 1,
            "dsm": rasters and rasters + 1, "ortho": rasters and (rasters + 2 if ortho_on else 0),
            "report": 1}
