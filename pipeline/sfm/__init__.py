"""Structure from motion for a folder of drone photos (``d2hc sfm PHOTOS WORKSPACE``).

``photos``: EXIF and the folder's problems; ``options``: the settings; ``steps``: copies,
features and matching with pycolmap in this process; ``parallel``: the same as Dask tasks per
batch; ``reconstruct``: the command (those steps, mapping, then georeferencing from the photos'
GPS); ``workspace``: the workspace's files and its georeference, which the COLMAP reader
applies (``Scene.crs``, ``Scene.world_offset``).
"""

from pipeline.sfm.reconstruct import SfmOptions, SfmResult, run_sfm
from pipeline.sfm.workspace import Georeference, read_georeference

__all__ = ["Georeference", "SfmOptions", "SfmResult", "read_georeference", "run_sfm"]
