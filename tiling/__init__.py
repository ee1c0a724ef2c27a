"""Tile geometry on the ground plane: ground frame, tile grid (core + halo), view-to-tile assignment.

Pure numpy, no I/O.
"""

from tiling.assign import ViewTileAssignment, assign_views_to_tiles
from tiling.ground import GroundFrame, estimate_up, ground_bounds, ground_frame_from_cameras
from tiling.grid import TileGrid, TilingConfig, plan_tile_grid, tile_size_for_target

__all__ = [
    "GroundFrame", "TileGrid", "TilingConfig", "ViewTileAssignment", "assign_views_to_tiles",
    "estimate_up", "ground_bounds", "ground_frame_from_cameras", "plan_tile_grid",
    "tile_size_for_target",
]
