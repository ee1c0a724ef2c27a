"""Scene readers: detect a folder's layout and convert it into ``pipeline.scene.Scene``.

Layouts, tried in this order: BlendedMVS, MVSNet / Tanks and Temples, COLMAP sparse model.
Every reader converts to the one convention of ``pipeline/scene/model.py`` (OpenCV
``cam_from_world``, K with integer pixel centres); ``read_scene`` then moves scenes far from
the origin near it (``Scene.recentred``) and sizes the views for the network with
``pipeline.scene.sizing.fit_scene``.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.scene.readers.colmap import find_colmap_model, read_colmap
from pipeline.scene.readers.mvsnet import BLENDEDMVS, MVSNET, read_mvsnet_layout
from pipeline.scene import Scene
from pipeline.scene.sizing import MaxSize, fit_scene
from pipeline.scene.view_selection import DEPTH_RANGE_MARGIN

LAYOUTS = ("blendedmvs", "mvsnet", "colmap")
_COLMAP_DESCRIPTION = ("colmap (sparse/ or sparse/0/ or the folder itself holding "
                       "cameras.bin|txt and images.bin|txt, plus images/)")


def detect_layout(path: str | os.PathLike) -> str:
    """The layout name of the scene folder ``path``; ValueError listing what was looked for."""
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: scene folder does not exist")
    if BLENDEDMVS.matches(root):
        return BLENDEDMVS.name
    if MVSNET.matches(root):
        return MVSNET.name
    if find_colmap_model(root) is not None:
        return "colmap"
    looked_for = "; ".join([BLENDEDMVS.describe(), MVSNET.describe(), _COLMAP_DESCRIPTION])
    raise ValueError(f"{root}: no known scene layout; looked for {looked_for}")


def read_scene(path: str | os.PathLike, work_dir: str | os.PathLike | None = None,
               max_size: MaxSize = None, *, multiple: int = 4,
               depth_margin: float = DEPTH_RANGE_MARGIN) -> Scene:
    """Read the scene in ``path`` (layout auto-detected), sized for inference.

    Args:
        work_dir: where a COLMAP model with distorted cameras gets its undistorted images
            (required for such a model, unused otherwise).
        max_size: longest image side in pixels after resizing (None: keep the file size;
            "auto": at most ``pipeline.scene.sizing.AUTO_MAX_SIZE_PX``).
        multiple: views are centre-cropped to multiples of this (1 with max_size None reads
            every view exactly as stored).
        depth_margin: how far a COLMAP view's depth range reaches beyond its sparse points'
            1-99% depths (``depth_ranges_from_points``); other layouts carry their ranges.
    """
    layout = detect_layout(path)
    if layout == "colmap":
        scene = read_colmap(path, work_dir=work_dir, depth_margin=depth_margin)
    else:
        scene = read_mvsnet_layout(path, BLENDEDMVS if layout == BLENDEDMVS.name else MVSNET)
    return fit_scene(scene.recentred(), max_size=max_size, multiple=multiple)


def read_run_scene(path: str | os.PathLike, section, work_dir: str | os.PathLike | None = None
                   ) -> Scene:
    """``read_scene`` as a run's ``scene`` config section (``pipeline.config.SceneSection``)
    says: the one way the driver, the workers and the commands read a run's scene, so that
    they all see the same views (and ``scene_fingerprint``)."""
    return read_scene(path, work_dir=work_dir, max_size=section.max_size_px,
                      multiple=section.size_multiple, depth_margin=section.depth_range_margin)
