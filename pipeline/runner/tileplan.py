"""The tile stage's result: the grid and, per tile, the views it reads (``OUT/tiles.json``).

Written once by the tile stage (atomically), read by the driver to plan the fuse tasks and by
``d2hc status``. Tiles whose halo no view's points reach are left out: they would be empty.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from tiling import TileGrid

from pipeline.io.atomic import write_text_atomic

TILE_PLAN_FILE = "tiles.json"
TILE_DIR = "tiles"
FORMAT = 1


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
    """Grid (None when no view kept a point), tiles to fuse, and the views the plan was made of."""

    grid: TileGrid | None
    tiles: tuple[TileEntry, ...]
    views: tuple[int, ...]
    num_points: int

    def to_dict(self) -> dict:
        return {"format": FORMAT, "grid": None if self.grid is None else self.grid.to_dict(),
                "views": list(self.views), "num_points": self.num_points,
                "tiles": [{"index": t.index, "id": t.id, "views": list(t.views),
                           "view_points": t.view_points} for t in self.tiles]}

    @classmethod
    def from_dict(cls, data: dict) -> "TilePlan":
        if data.get("format") != FORMAT:
            raise ValueError(f"tile plan: format {data.get('format')!r}, expected {FORMAT}")
        grid = None if data["grid"] is None else TileGrid.from_dict(data["grid"])
        tiles = tuple(TileEntry(int(t["index"]), str(t["id"]), tuple(int(v) for v in t["views"]),
                                int(t["view_points"])) for t in data["tiles"])
        return cls(grid, tiles, tuple(int(v) for v in data["views"]), int(data["num_points"]))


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
