"""The scene: what a run reads, in one package (as COLMAP keeps its ``scene/``).

- ``model``: ``Scene``, ``View``, ``ImageTransform``, the one camera convention every reader
  produces and every stage consumes (re-exported here: ``from pipeline.scene import Scene``);
- ``readers``: a folder's layout (COLMAP, MVSNet / BlendedMVS, d2hc's own) into a ``Scene``;
- ``view_selection``: each view's source views (MVSNet's pair scores, or COLMAP's);
- ``sizing``: the size the network runs at (``scene.max_size_px``, ``auto``).
"""

from pipeline.scene.model import RECENTRE_ABOVE_M, ImageTransform, Scene, View

__all__ = ["RECENTRE_ABOVE_M", "ImageTransform", "Scene", "View"]
