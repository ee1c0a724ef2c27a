"""Pure array functions: consistency filtering (and the dynamic check's lambda per view),
depth fusion, back-projection, normals, a tile's fused cloud (which tile owns a point:
``tile_cloud.TileAssembler``), DSM and orthophoto numerics, metrics.

No file I/O here: given tensors and cameras (see each module's ``Convention:``), return tensors.
``fusion.metrics`` (depth and point-cloud metrics, open3d KD-trees) is imported on its own so
that filtering workers do not load open3d.
"""

from fusion.backproject import ViewPoints, backproject, concat_view_points, view_points
from fusion.consistency import FilterConfig, FilterResult, check_consistency, filter_depth
from fusion.normals import normals_from_depth
from fusion.reprojection import Reprojection, reproject, stack_depth_maps
from fusion.tile_cloud import TileAssembler, TileCloud, merge_keys, view_part, voxel_average

__all__ = [
    "FilterConfig", "FilterResult", "Reprojection", "ViewPoints", "backproject",
    "check_consistency", "concat_view_points", "filter_depth", "normals_from_depth", "reproject",
    "stack_depth_maps", "view_points", "TileAssembler", "TileCloud", "merge_keys", "view_part",
    "voxel_average",
]
