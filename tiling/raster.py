"""A north-up raster of square cells on a global lattice in product coordinates.

Convention:
    Product coordinates are a 2D (x, y) plane with z up, metres (a projected CRS such as UTM,
    or a local frame). All rasters of a run share one lattice: cell edges lie at integer
    multiples of ``cell_m``, ``x = k * cell_m`` and ``y = k * cell_m``; lattice index ``k``
    names the edge. A ``RasterGrid`` is a window of that lattice: column ``j`` spans
    ``[(col0 + j) * cell_m, (col0 + j + 1) * cell_m)`` in x, and row ``i`` (rows go down, y
    decreasing) spans ``[(row0 - i - 1) * cell_m, (row0 - i) * cell_m)`` in y, so
    ``row0 * cell_m`` is the top edge of row 0. Cells are half-open like the tile cores of
    ``tiling.grid``: a point on a vertical edge belongs to the cell to its right (east), a
    point on a horizontal edge to the cell above it (north). Edges and centres are always
    computed as an integer lattice index times ``cell_m`` in float64 (centres as
    ``(k + 0.5) * cell_m``), never by accumulating steps, so grids that share an edge agree on
    it to the last bit even at UTM eastings of 500 000 m with 0.1 m cells.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np
from affine import Affine

_FIELDS = ("cell_m", "col0", "row0", "width", "height")


def _lattice_cell(values: np.ndarray, cell_m: float) -> np.ndarray:
    """(N,) finite coordinates -> (N,) float64 lattice cells k, ``k*cell_m <= v < (k+1)*cell_m``.

    ``floor(v / cell_m)`` can be one off for values on or next to an edge (the division
    rounds); one correction step each way makes it exact against the float64 edges
    ``k * cell_m``, which are strictly increasing in k.
    """
    k = np.floor(values / cell_m)
    k += (k + 1) * cell_m <= values
    k -= k * cell_m > values
    return k


def _check_bounds(bounds_xy, name: str, allow_infinite: bool) -> tuple[float, float, float, float]:
    try:
        x0, y0, x1, y1 = (float(v) for v in bounds_xy)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: bounds must be 4 numbers (x0, y0, x1, y1), "
                         f"got {bounds_xy!r}") from None
    values = np.array([x0, y0, x1, y1])
    ok = ~np.isnan(values).any() if allow_infinite else np.isfinite(values).all()
    if not ok or x0 > x1 or y0 > y1:
        kind = "non-NaN" if allow_infinite else "finite"
        raise ValueError(f"{name}: bounds must be {kind} (x0, y0, x1, y1) with x0 <= x1 and "
                         f"y0 <= y1, got {bounds_xy!r}")
    return x0, y0, x1, y1


@dataclass(frozen=True)
class RasterGrid:
    """A ``height`` x ``width`` window of the lattice of ``cell_m`` cells (see module doc)."""

    cell_m: float
    """Side of a square cell, metres; also the lattice spacing."""
    col0: int
    """Lattice index of the left (west) edge of column 0: ``x_left = col0 * cell_m``."""
    row0: int
    """Lattice index of the top (north) edge of row 0: ``y_top = row0 * cell_m``."""
    width: int
    """Number of columns (>= 1)."""
    height: int
    """Number of rows (>= 1)."""

    def __post_init__(self) -> None:
        cell = self.cell_m
        if isinstance(cell, bool) or not isinstance(cell, (int, float, np.floating, np.integer)) \
                or not (math.isfinite(cell) and cell > 0):
            raise ValueError(f"RasterGrid: cell_m must be a positive finite number, got {cell!r}")
        object.__setattr__(self, "cell_m", float(cell))
        for name in ("col0", "row0", "width", "height"):
            value = getattr(self, name)
            try:
                if isinstance(value, bool):
                    raise TypeError
                object.__setattr__(self, name, operator.index(value))
            except TypeError:
                raise ValueError(f"RasterGrid: {name} must be an integer, got {value!r}") from None
        if self.width < 1 or self.height < 1:
            raise ValueError(f"RasterGrid: need at least one row and column, "
                             f"got {self.height}x{self.width}")

    # --- construction -----------------------------------------------------------------------
    @classmethod
    def covering(cls, bounds_xy, cell_m: float) -> "RasterGrid":
        """The smallest grid of ``cell_m`` cells holding every point of the closed rectangle.

        ``bounds_xy``: finite (x0, y0, x1, y1), e.g. the min / max of a point cloud. Every point
        with ``x0 <= x <= x1`` and ``y0 <= y <= y1`` falls in a cell of the result, so a maximum
        that lies exactly on a lattice edge adds the column (row) beyond it (cells are
        half-open). For the cells of a half-open rectangle use ``sub_grid``.
        """
        x0, y0, x1, y1 = _check_bounds(bounds_xy, "RasterGrid.covering", allow_infinite=False)
        cell = float(cell_m)
        if not (math.isfinite(cell) and cell > 0):
            raise ValueError(f"RasterGrid.covering: cell_m must be positive, got {cell_m!r}")
        kx = _lattice_cell(np.array([x0, x1]), cell)
        ky = _lattice_cell(np.array([y0, y1]), cell)
        return cls(cell, int(kx[0]), int(ky[1]) + 1, int(kx[1] - kx[0]) + 1,
                   int(ky[1] - ky[0]) + 1)

    # --- geometry ---------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(height, width), the shape of a band of this grid."""
        return self.height, self.width

    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): outer cell edges, west, south, east, north."""
        c = self.cell_m
        return (self.col0 * c, (self.row0 - self.height) * c, (self.col0 + self.width) * c,
                self.row0 * c)

    def transform(self) -> Affine:
        """Affine mapping (col, row) pixel-corner coordinates to (x, y), as GeoTIFF stores it."""
        c = self.cell_m
        return Affine(c, 0.0, self.col0 * c, 0.0, -c, self.row0 * c)

    def x_edges(self) -> np.ndarray:
        """(W + 1,) float64 x of the column edges, west to east."""
        return (self.col0 + np.arange(self.width + 1, dtype=np.float64)) * self.cell_m

    def y_edges(self) -> np.ndarray:
        """(H + 1,) float64 y of the row edges, top (north) to bottom."""
        return (self.row0 - np.arange(self.height + 1, dtype=np.float64)) * self.cell_m

    def centres(self) -> np.ndarray:
        """(H, W, 2) float64 (x, y) of the cell centres."""
        cx = (self.col0 + np.arange(self.width, dtype=np.float64) + 0.5) * self.cell_m
        cy = (self.row0 - np.arange(self.height, dtype=np.float64) - 0.5) * self.cell_m
        out = np.empty((self.height, self.width, 2), dtype=np.float64)
        out[..., 0] = cx[None, :]
        out[..., 1] = cy[:, None]
        return out

    def cell_of_xy(self, xy) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) points -> (rows (N,), cols (N,)) int64 indices into this grid.

        Points outside the grid or with a non-finite coordinate get -1 in both arrays. Edge
        points follow the half-open rule of the module doc (east / north cell), exactly
        against the float64 edges of ``x_edges`` / ``y_edges``.
        """
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"RasterGrid.cell_of_xy: expected (N, 2) points, got {xy.shape}")
        finite = np.isfinite(xy).all(axis=1)
        kx = _lattice_cell(np.where(finite, xy[:, 0], 0.0), self.cell_m)
        ky = _lattice_cell(np.where(finite, xy[:, 1], 0.0), self.cell_m)
        cols = kx - self.col0
        rows = (self.row0 - 1) - ky
        inside = finite & (cols >= 0) & (cols < self.width) & (rows >= 0) & (rows < self.height)
        rows = np.where(inside, rows, -1).astype(np.int64)
        cols = np.where(inside, cols, -1).astype(np.int64)
        return rows, cols

    # --- sub-grids --------------------------------------------------------------------------
    def _check_lattice(self, other: "RasterGrid", name: str) -> None:
        if not isinstance(other, RasterGrid):
            raise TypeError(f"RasterGrid.{name}: expected a RasterGrid, got {type(other).__name__}")
        if other.cell_m != self.cell_m:
            raise ValueError(f"RasterGrid.{name}: grids are on different lattices (cell_m "
                             f"{other.cell_m!r} vs {self.cell_m!r})")

    def window(self, other: "RasterGrid") -> tuple[int, int]:
        """(row_off, col_off) of ``other``'s row 0 / column 0 inside this grid.

        ``other`` must have the same ``cell_m`` (hence lie on the same lattice) and lie wholly
        inside this grid; ValueError otherwise. ``full[r:r + other.height, c:c + other.width]``
        is then ``other``'s block (see ``slices``).
        """
        self._check_lattice(other, "window")
        row_off, col_off = self.row0 - other.row0, other.col0 - self.col0
        if row_off < 0 or col_off < 0 or row_off + other.height > self.height \
                or col_off + other.width > self.width:
            raise ValueError(f"RasterGrid.window: {other} does not lie inside {self}")
        return row_off, col_off

    def slices(self, other: "RasterGrid") -> tuple[slice, slice]:
        """(row slice, column slice) of ``other``'s block in an (H, W) array of this grid."""
        r, c = self.window(other)
        return slice(r, r + other.height), slice(c, c + other.width)

    def sub_grid(self, bounds_xy) -> "RasterGrid | None":
        """The cells of this grid whose centres lie in a half-open rectangle, or None if none do.

        ``bounds_xy`` (x0, y0, x1, y1) selects centres with ``x0 <= x < x1`` and
        ``y0 <= y < y1``; sides may be -inf / +inf (e.g. the outer tile cores of
        ``TileGrid.core_bounds``). Rectangles that partition the plane hence partition the
        cells: each cell lands in exactly one sub-grid, whether or not their edges lie on the
        lattice.
        """
        x0, y0, x1, y1 = _check_bounds(bounds_xy, "RasterGrid.sub_grid", allow_infinite=True)
        cx = (self.col0 + np.arange(self.width, dtype=np.float64) + 0.5) * self.cell_m
        kb = self.row0 - self.height  # lattice index of the bottom edge of the last row
        cy = (kb + np.arange(self.height, dtype=np.float64) + 0.5) * self.cell_m  # ascending
        j0, j1 = np.searchsorted(cx, [x0, x1], side="left")
        k0, k1 = np.searchsorted(cy, [y0, y1], side="left")
        if j1 <= j0 or k1 <= k0:
            return None
        return RasterGrid(self.cell_m, self.col0 + int(j0), kb + int(k1), int(j1 - j0),
                          int(k1 - k0))

    # --- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-safe form; floats and ints round-trip exactly through ``json``."""
        return {name: getattr(self, name) for name in _FIELDS}

    @classmethod
    def from_dict(cls, data: dict) -> "RasterGrid":
        """Inverse of ``to_dict``; ValueError on missing or unknown keys."""
        keys = set(data)
        if keys != set(_FIELDS):
            missing, unknown = sorted(set(_FIELDS) - keys), sorted(keys - set(_FIELDS))
            raise ValueError(f"RasterGrid.from_dict: expected keys {sorted(_FIELDS)}, missing "
                             f"{missing}, unknown {unknown}")
        return cls(**{name: data[name] for name in _FIELDS})
