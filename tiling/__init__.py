"""Tile geometry on the ground plane: ground frame, tile grid (core + halo), view-to-tile assignment,
and a run's tile layout (``tiling.layout``: grid and raster from the views' bounds, the ground
sample distance the raster's cell comes from).

Pure numpy, no I/O.
"""

from tiling.assign import ViewTileAssignment, assign_views_to_tiles
from tiling.ground import GroundFrame, estimate_up, ground_bounds, ground_frame_from_cameras
from tiling.grid import TileGrid, TilingConfig, align_grid, plan_tile_grid, tile_size_for_target
from tiling.product_frame import ProductFrame, crs_ground_frame

__all__ = [
    "GroundFrame", "ProductFrame", "TileGrid", "TilingConfig", "ViewTileAssignment",
    "align_grid", "assign_views_to_tiles", "crs_ground_frame", "estimate_up", "ground_bounds",
    "ground_frame_from_cameras", "plan_tile_grid", "tile_size_for_target",
]
