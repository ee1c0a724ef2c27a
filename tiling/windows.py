"""Windows of a raster: rectangles of cells that cut an (H, W) raster into pieces processed one
at a time (the windowed mosaics), sized from a memory budget.

Convention:
    A ``Window`` is (row, col, height, width) in the cells of one raster, rows down from the
    north edge as in ``tiling.raster``; ``array[window.slices()]`` is its block of an (H, W)
    array of that raster. ``raster_windows`` cuts the raster row-major into windows whose
    sides are multiples of ``align`` (the GeoTIFF block side) except at the east and south
    ends, so a window writes whole blocks of the file. A window ``grown`` by a halo is
    clipped to the raster: it has no cells beyond the raster's edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Window:
    """``height`` x ``width`` cells from (``row``, ``col``) of a raster."""

    row: int
    col: int
    height: int
    width: int

    def slices(self) -> tuple[slice, slice]:
        """(row slice, column slice) of this window in an array of the whole raster."""
        return slice(self.row, self.row + self.height), slice(self.col, self.col + self.width)

    def grown(self, halo: int, shape: tuple[int, int]) -> "Window":
        """This window and ``halo`` cells around it, clipped to a raster of ``shape`` (H, W)."""
        r0, c0 = max(0, self.row - halo), max(0, self.col - halo)
        r1 = min(shape[0], self.row + self.height + halo)
        c1 = min(shape[1], self.col + self.width + halo)
        return Window(r0, c0, r1 - r0, c1 - c0)

    def within(self, outer: "Window") -> tuple[slice, slice]:
        """(row slice, column slice) of this window in an array of ``outer``, which holds it."""
        r, c = self.row - outer.row, self.col - outer.col
        if r < 0 or c < 0 or r + self.height > outer.height or c + self.width > outer.width:
            raise ValueError(f"Window.within: {self} does not lie inside {outer}")
        return slice(r, r + self.height), slice(c, c + self.width)


def window_side(budget_bytes: float, bytes_per_cell: float, halo: int = 0,
                align: int = 512) -> int:
    """The largest multiple of ``align`` (at least ``align``) whose square window, grown by
    ``halo`` on every side, takes at most ``budget_bytes`` at ``bytes_per_cell``."""
    if not (budget_bytes > 0 and bytes_per_cell > 0 and align >= 1 and halo >= 0):
        raise ValueError(f"window_side: need positive budget, bytes per cell and align, halo >= "
                         f"0; got {budget_bytes!r}, {bytes_per_cell!r}, {align!r}, {halo!r}")
    side = math.isqrt(int(budget_bytes / bytes_per_cell)) - 2 * halo
    return max(align, side // align * align)


def raster_windows(shape: tuple[int, int], side: int) -> list[Window]:
    """Row-major windows of ``side`` x ``side`` cells (smaller at the east and south ends)
    that partition a raster of ``shape`` (H, W): every cell in exactly one."""
    height, width = shape
    if side < 1 or height < 0 or width < 0:
        raise ValueError(f"raster_windows: need side >= 1 and a shape >= 0, got {side}, {shape}")
    return [Window(r, c, min(side, height - r), min(side, width - c))
            for r in range(0, height, side) for c in range(0, width, side)]
