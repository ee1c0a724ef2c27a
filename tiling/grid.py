"""A regular grid of square tiles on the ground plane, each a core plus a halo.

Convention:
    Tiles live in ground (u, v) coordinates of a ``GroundFrame`` (see ``tiling.ground``). Column
    ``c`` runs along u and row ``r`` along v; the flat tile index is ``r * num_cols + c`` and the
    printable id is ``t_{r:03d}_{c:03d}``. The grid's cell edges are
    ``edges_u[k] = origin_uv[0] + k * tile_size_m`` (k = 0..num_cols), likewise along v. Cores are
    half-open cells ``[edges_u[c], edges_u[c + 1]) x [edges_v[r], edges_v[r + 1])`` except that the
    outer cores extend to infinity outwards, so the cores partition the whole plane: every finite
    point belongs to exactly one core, even one just outside the grid's nominal extent. A halo is
    its core grown by ``halo_m`` on every side (closed); it holds the neighbours that an operation
    reaching ``halo_m`` needs near the core's border.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from tiling.ground import GroundFrame

_TILE_ID = re.compile(r"^t_(\d+)_(\d+)$")


@dataclass(frozen=True)
class TilingConfig:
    """How to cut the ground plane into tiles: give exactly one of the two sizes."""

    tile_size_m: float | None = None
    """Side of a square tile core, scene units."""
    target_points_per_tile: int | None = None
    """Choose the side so a tile's core holds about this many points (see ``tile_size_for_target``)."""
    halo_m: float = 0.0
    """How far the per-tile operation reaches beyond the core, scene units."""

    def __post_init__(self) -> None:
        if (self.tile_size_m is None) == (self.target_points_per_tile is None):
            raise ValueError("tiling config: give exactly one of tile_size_m and "
                             f"target_points_per_tile (got {self.tile_size_m!r} and "
                             f"{self.target_points_per_tile!r})")
        size = self.tile_size_m
        if size is not None and not (np.isfinite(size) and size > 0):
            raise ValueError(f"tiling config: tile_size_m must be a positive number, got {size!r}")
        if self.target_points_per_tile is not None and self.target_points_per_tile < 1:
            raise ValueError("tiling config: target_points_per_tile must be >= 1, "
                             f"got {self.target_points_per_tile!r}")
        if not (np.isfinite(self.halo_m) and self.halo_m >= 0):
            raise ValueError(f"tiling config: halo_m must be >= 0, got {self.halo_m!r}")


@dataclass(frozen=True, eq=False)
class TileGrid:
    """Tiles of side ``tile_size_m`` in ``num_rows`` x ``num_cols``, lower corner ``origin_uv``."""

    frame: GroundFrame
    origin_uv: tuple[float, float]
    tile_size_m: float
    num_rows: int
    num_cols: int
    halo_m: float = 0.0

    def __post_init__(self) -> None:
        if self.num_rows < 1 or self.num_cols < 1:
            raise ValueError(f"TileGrid: need at least one row and column, "
                             f"got {self.num_rows}x{self.num_cols}")
        if not (np.isfinite(self.tile_size_m) and self.tile_size_m > 0):
            raise ValueError(f"TileGrid: tile_size_m must be positive, got {self.tile_size_m!r}")
        if not (np.isfinite(self.halo_m) and self.halo_m >= 0):
            raise ValueError(f"TileGrid: halo_m must be >= 0, got {self.halo_m!r}")
        object.__setattr__(self, "origin_uv", (float(self.origin_uv[0]), float(self.origin_uv[1])))

    @classmethod
    def covering(cls, frame: GroundFrame, bounds_uv, tile_size_m: float,
                 halo_m: float = 0.0) -> "TileGrid":
        """The smallest grid whose nominal extent holds ``bounds_uv`` (u0, v0, u1, v1), centred."""
        u0, v0, u1, v1 = (float(x) for x in bounds_uv)
        if not (np.isfinite([u0, v0, u1, v1]).all() and u0 <= u1 and v0 <= v1):
            raise ValueError(f"TileGrid.covering: bounds must be finite (u0, v0, u1, v1) with "
                             f"u0 <= u1 and v0 <= v1, got {bounds_uv!r}")
        cols = max(1, int(np.ceil((u1 - u0) / tile_size_m)))
        rows = max(1, int(np.ceil((v1 - v0) / tile_size_m)))
        origin = (0.5 * (u0 + u1 - cols * tile_size_m), 0.5 * (v0 + v1 - rows * tile_size_m))
        return cls(frame, origin, float(tile_size_m), rows, cols, float(halo_m))

    # --- indices and ids -------------------------------------------------------------------
    @property
    def num_tiles(self) -> int:
        return self.num_rows * self.num_cols

    def row_col(self, index) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of flat tile index (scalar or array)."""
        index = np.asarray(index)
        if np.any((index < 0) | (index >= self.num_tiles)):
            raise IndexError(f"tile index out of range 0..{self.num_tiles - 1}: {index}")
        return index // self.num_cols, index % self.num_cols

    def tile_id(self, index: int) -> str:
        """Printable id ``t_RRR_CCC`` of a flat tile index (more digits on grids over 1000 wide)."""
        r, c = self.row_col(int(index))
        digits = max(3, len(str(max(self.num_rows, self.num_cols) - 1)))
        return f"t_{int(r):0{digits}d}_{int(c):0{digits}d}"

    def index_of_id(self, tile_id: str) -> int:
        """Flat index of a tile id; ValueError when malformed or outside the grid."""
        m = _TILE_ID.match(tile_id)
        if m is None:
            raise ValueError(f"tile id {tile_id!r}: expected 't_<row>_<col>', e.g. 't_003_007'")
        r, c = int(m.group(1)), int(m.group(2))
        if r >= self.num_rows or c >= self.num_cols:
            raise ValueError(f"tile id {tile_id!r} is outside the {self.num_rows}x{self.num_cols} grid")
        return r * self.num_cols + c

    # --- geometry ---------------------------------------------------------------------------
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Nominal cell edges: u (num_cols + 1,) and v (num_rows + 1,)."""
        s = self.tile_size_m
        return (self.origin_uv[0] + s * np.arange(self.num_cols + 1),
                self.origin_uv[1] + s * np.arange(self.num_rows + 1))

    def core_bounds(self) -> np.ndarray:
        """(T, 4) core rectangles (u0, v0, u1, v1), half-open; outer sides are -inf / +inf."""
        eu, ev = self.edges()
        eu[0], eu[-1], ev[0], ev[-1] = -np.inf, np.inf, -np.inf, np.inf
        rows, cols = np.divmod(np.arange(self.num_tiles), self.num_cols)
        return np.stack([eu[cols], ev[rows], eu[cols + 1], ev[rows + 1]], axis=1)

    def halo_bounds(self) -> np.ndarray:
        """(T, 4) halo rectangles: cores grown by ``halo_m`` (closed)."""
        h = self.halo_m
        return self.core_bounds() + np.array([-h, -h, h, h])

    def nominal_bounds(self) -> np.ndarray:
        """(T, 4) finite cell rectangles, for display and output file extents."""
        eu, ev = self.edges()
        rows, cols = np.divmod(np.arange(self.num_tiles), self.num_cols)
        return np.stack([eu[cols], ev[rows], eu[cols + 1], ev[rows + 1]], axis=1)

    def tile_of_uv(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) ground (u, v) -> (N,) int64 flat tile index of the core holding each point.

        Non-finite points get -1. A point on an inner edge belongs to the tile above / right
        of it (half-open cores).
        """
        uv = np.asarray(uv, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"tile_of_uv: expected (N, 2) ground coordinates, got {uv.shape}")
        eu, ev = self.edges()
        cols = np.searchsorted(eu[1:-1], uv[:, 0], side="right")
        rows = np.searchsorted(ev[1:-1], uv[:, 1], side="right")
        index = rows * self.num_cols + cols
        index[~np.isfinite(uv).all(axis=1)] = -1
        return index.astype(np.int64)

    def tile_of_points(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) int64 flat tile index (-1 for non-finite points)."""
        p = np.asarray(points_world, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"tile_of_points: expected (N, 3) world points, got {p.shape}")
        return self.tile_of_uv(self.frame.to_ground(p)[:, :2])

    def core_mask(self, tile: int, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: which of (N, 3) world points lie in the core of ``tile``."""
        self.row_col(tile)
        return self.tile_of_points(points_world) == tile

    def halo_mask(self, tile: int, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: which of (N, 3) world points lie in the (closed) halo of ``tile``."""
        self.row_col(tile)
        uv = self.frame.to_ground(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))[:, :2]
        u0, v0, u1, v1 = self.halo_bounds()[tile]
        return (uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1)

    # --- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-friendly form (floats round-trip exactly)."""
        return {"frame": self.frame.to_dict(), "origin_uv": list(self.origin_uv),
                "tile_size_m": self.tile_size_m, "num_rows": self.num_rows,
                "num_cols": self.num_cols, "halo_m": self.halo_m}

    @classmethod
    def from_dict(cls, data: dict) -> "TileGrid":
        """Inverse of ``to_dict``."""
        return cls(GroundFrame.from_dict(data["frame"]), tuple(data["origin_uv"]),
                   float(data["tile_size_m"]), int(data["num_rows"]), int(data["num_cols"]),
                   float(data["halo_m"]))


def _union_area(bounds: np.ndarray, raster_cells: int) -> float:
    """Area covered by the union of (V, 4) rectangles, rasterised at ``raster_cells`` on the long side.

    A raster cell counts when its centre lies in some rectangle; rectangles aligned with the
    raster give the exact area.
    """
    lo, hi = bounds[:, :2].min(axis=0), bounds[:, 2:].max(axis=0)
    cell = max(hi - lo) / raster_cells
    nx, ny = (int(n) for n in np.maximum(1, np.ceil((hi - lo) / cell)))
    c0 = np.ceil((bounds[:, 0] - lo[0]) / cell - 0.5).astype(np.int64)
    c1 = np.floor((bounds[:, 2] - lo[0]) / cell - 0.5).astype(np.int64)
    r0 = np.ceil((bounds[:, 1] - lo[1]) / cell - 0.5).astype(np.int64)
    r1 = np.floor((bounds[:, 3] - lo[1]) / cell - 0.5).astype(np.int64)
    c0, r0 = np.maximum(c0, 0), np.maximum(r0, 0)
    c1, r1 = np.minimum(c1, nx - 1), np.minimum(r1, ny - 1)
    keep = (c0 <= c1) & (r0 <= r1)
    c0, c1, r0, r1 = c0[keep], c1[keep] + 1, r0[keep], r1[keep] + 1
    diff = np.zeros((ny + 1, nx + 1), dtype=np.int64)
    np.add.at(diff, (r0, c0), 1)
    np.add.at(diff, (r0, c1), -1)
    np.add.at(diff, (r1, c0), -1)
    np.add.at(diff, (r1, c1), 1)
    coverage = diff.cumsum(axis=0).cumsum(axis=1)[:ny, :nx]
    return float(np.count_nonzero(coverage) * cell * cell)


def tile_size_for_target(view_point_counts: np.ndarray, view_bounds_uv: np.ndarray,
                         target_points_per_tile: int, raster_cells: int = 1024) -> float:
    """Tile side so that a tile's core holds about ``target_points_per_tile`` points.

    Estimate: the scene's points (sum of ``view_point_counts``, (V,)) spread evenly over the area
    covered by the union of the views' ground footprints (``view_bounds_uv``, (V, 4)
    (u0, v0, u1, v1)); the union, not the sum, of footprint areas, so overlapping views raise
    the density instead of the area. A tile placed anywhere in the covered area then expects
    ``density * side**2`` points, hence ``side = sqrt(target / density)``. Tiles on the border
    of the covered area hold fewer, tiles where more views overlap hold more; the halo adds
    ``density * ((side + 2 halo)**2 - side**2)`` points a tile reads but does not own.
    Views with no points or non-finite bounds are ignored. The side grows as the square root
    of the target.
    """
    counts = np.asarray(view_point_counts, dtype=np.float64).reshape(-1)
    bounds = np.asarray(view_bounds_uv, dtype=np.float64)
    if bounds.shape != (len(counts), 4):
        raise ValueError(f"tile_size_for_target: view_bounds_uv must be ({len(counts)}, 4), "
                         f"got {bounds.shape}")
    if target_points_per_tile < 1:
        raise ValueError(f"tile_size_for_target: target must be >= 1, got {target_points_per_tile}")
    keep = (counts > 0) & np.isfinite(bounds).all(axis=1) & (bounds[:, 2] >= bounds[:, 0]) \
        & (bounds[:, 3] >= bounds[:, 1])
    area = _union_area(bounds[keep], raster_cells) if keep.any() else 0.0
    if area <= 0:
        raise ValueError("tile_size_for_target: the views' footprints cover no area "
                         "(no view has points spread over a 2D region); set tile_size_m instead")
    density = counts[keep].sum() / area
    return float(np.sqrt(target_points_per_tile / density))


def plan_tile_grid(frame: GroundFrame, config: TilingConfig, view_bounds_uv: np.ndarray,
                   view_point_counts: np.ndarray | None = None) -> TileGrid:
    """The grid over the union of the views' ground bounds ((V, 4) u0, v0, u1, v1; NaN rows skipped).

    The tile side is ``config.tile_size_m`` or, with ``config.target_points_per_tile``, the
    estimate of ``tile_size_for_target`` from ``view_point_counts`` (V,).
    """
    bounds = np.asarray(view_bounds_uv, dtype=np.float64).reshape(-1, 4)
    finite = bounds[np.isfinite(bounds).all(axis=1)]
    if len(finite) == 0:
        raise ValueError("plan_tile_grid: no view has finite ground bounds (no filtered points)")
    union = np.concatenate([finite[:, :2].min(axis=0), finite[:, 2:].max(axis=0)])
    if config.tile_size_m is not None:
        size = config.tile_size_m
    else:
        if view_point_counts is None:
            raise ValueError("plan_tile_grid: target_points_per_tile needs per-view point counts")
        size = tile_size_for_target(view_point_counts, bounds, config.target_points_per_tile)
    return TileGrid.covering(frame, union, size, config.halo_m)


def align_grid(grid: TileGrid, cell_m: float, lattice_offset_uv=(0.0, 0.0)) -> TileGrid:
    """``grid`` with its edges moved onto a raster lattice, so that every raster cell lies in
    exactly one tile core.

    The lattice has edges at ``k * cell_m - lattice_offset_uv`` in ground (u, v) (edges at
    multiples of ``cell_m`` in coordinates that are ground + ``lattice_offset_uv``). The tile
    side becomes the next multiple of ``cell_m`` and the origin moves down onto the lattice
    (the outer cores reach to infinity, so every point still has its tile).
    """
    if not (np.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"align_grid: cell_m must be positive, got {cell_m!r}")
    size = float(np.ceil(grid.tile_size_m / cell_m - 1e-9) * cell_m)
    offset = np.asarray(lattice_offset_uv, dtype=np.float64)
    origin = np.floor((np.asarray(grid.origin_uv) + offset) / cell_m) * cell_m - offset
    return TileGrid(grid.frame, (float(origin[0]), float(origin[1])), size, grid.num_rows,
                    grid.num_cols, grid.halo_m)
