"""Export any Scene in the MVSNet / Tanks and Temples layout.

Output::

    images/%08d.jpg|png   the file copied when the view reads it unchanged, else the resized
                          and cropped image re-encoded (JPEG quality ``jpeg_quality`` or PNG)
    cams/%08d_cam.txt     K and cam_from_world of the view as read (in the input's coordinates:
                          a recentred scene's offset is put back), four depth numbers
    pair.txt              the view's neighbours, ids = view indices
    view_names.json       {"%08d": original view name}, so names survive a round trip

Convention: ids are the view's index in ``Scene.views``; K keeps integer pixel centres.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from pipeline.image_io import read_image, write_image
from pipeline.io.atomic import atomic_path, write_text_atomic
from pipeline.io.mvsnet_cam import write_cam_file, write_pair_file
from pipeline.scene.readers.mvsnet import NAMES_FILE
from pipeline.scene import Scene


def _image_suffix(path: Path) -> str:
    return ".png" if path.suffix.lower() == ".png" else ".jpg"


def write_mvsnet_scene(scene: Scene, out_dir: str | os.PathLike, depth_num: int = 192,
                       jpeg_quality: int = 95) -> Path:
    """Write ``scene`` into ``out_dir`` (created; its images/ and cams/ must be empty)."""
    out = Path(out_dir)
    no_range = [v.name for v in scene.views if v.depth_min is None or v.depth_max is None]
    if no_range:
        raise ValueError(f"scene {scene.root}: view(s) {', '.join(no_range[:5])}"
                         f"{' ...' if len(no_range) > 5 else ''} have no depth range; "
                         "MVSNet cam files need DEPTH_MIN and DEPTH_MAX")
    for sub in ("images", "cams"):
        folder = out / sub
        if folder.is_dir() and any(folder.iterdir()):
            raise ValueError(f"{folder}: already holds files; export into an empty folder")
        folder.mkdir(parents=True, exist_ok=True)

    names = {}
    for k, view in enumerate(scene.views):
        stem = f"{k:08d}"
        names[stem] = view.name
        source = Path(view.image_path)
        target = out / "images" / (stem + _image_suffix(source))
        if view.transform is None and source.suffix.lower() in (".jpg", ".jpeg", ".png"):
            with atomic_path(target) as tmp:
                shutil.copyfile(source, tmp)
        else:
            write_image(target, read_image(view), jpeg_quality=jpeg_quality)
        write_cam_file(out / "cams" / f"{stem}_cam.txt", scene.file_cam_from_world(k), view.K,
                       view.depth_min, view.depth_max, depth_num)
    write_pair_file(out / "pair.txt", {k: list(v.neighbors) for k, v in enumerate(scene.views)})
    write_text_atomic(out / NAMES_FILE, json.dumps(names, indent=1) + "\n")
    return out
