"""Readers for the MVSNet-family layouts: MVSNet / Tanks and Temples, and BlendedMVS.

Layouts (REFERENCE section 3)::

    MVSNet / Tanks:  images/%08d.jpg|png   cams/%08d_cam.txt   pair.txt
    BlendedMVS:      blended_images/%08d.jpg (``*_masked.jpg`` ignored)   cams/%08d_cam.txt
                     cams/pair.txt   [rendered_depth_maps/%08d.pfm ground truth]

Convention: cam files already hold ``cam_from_world`` (OpenCV axes) and K with integer pixel
centres, so they are taken as they are. Views are sorted by name; pair ids are the integer
image stems and are mapped to indices into ``Scene.views``. An optional ``view_names.json``
(written by ``pipeline.writers.mvsnet``) maps stems back to original view names.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from pipeline.image_io import image_size
from pipeline.io.mvsnet_cam import read_cam_files, read_pair_file
from pipeline.scene import Scene, View

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
NAMES_FILE = "view_names.json"
_CAM_RE = re.compile(r"^(\d+)_cam\.txt$")


@dataclass(frozen=True)
class MVSNetLayout:
    """Where one layout keeps its files, relative to the scene folder."""

    name: str
    image_dir: str
    cam_dir: str
    pair_files: tuple[str, ...]  # first existing one is used
    depth_gt_dir: str | None = None
    ignore_suffix: str | None = None  # image stems ending like this are skipped

    def matches(self, root: Path) -> bool:
        return (root / self.image_dir).is_dir() and (root / self.cam_dir).is_dir() and \
            any((root / p).is_file() for p in self.pair_files)

    def describe(self) -> str:
        return f"{self.name} ({self.image_dir}/, {self.cam_dir}/, {' or '.join(self.pair_files)})"


MVSNET = MVSNetLayout("mvsnet", "images", "cams", ("pair.txt", "cams/pair.txt"))
BLENDEDMVS = MVSNetLayout("blendedmvs", "blended_images", "cams", ("cams/pair.txt", "pair.txt"),
                          depth_gt_dir="rendered_depth_maps", ignore_suffix="_masked")


def _image_files(root: Path, layout: MVSNetLayout) -> dict[int, Path]:
    """{integer id: image path}, in name order; ValueError on a non-integer stem or a duplicated
    id. One ``os.scandir`` (names compared as strings, as sorted paths of one folder are)."""
    folder = root / layout.image_dir
    with os.scandir(folder) as entries:
        found = sorted((e.name, e) for e in entries
                       if e.name.lower().endswith(IMAGE_SUFFIXES) and not e.name.startswith("."))
    out: dict[int, Path] = {}
    for name, entry in found:   # hidden: a temporary a killed writer left (io.atomic)
        stem = name[:name.rindex(".")]
        if (layout.ignore_suffix and stem.endswith(layout.ignore_suffix)) or not entry.is_file():
            continue
        if not stem.isdigit():
            raise ValueError(f"{entry.path}: {layout.name} images are named by integer id "
                             f"(like 00000012{name[len(stem):]}), got stem {stem!r}")
        view_id = int(stem)
        if view_id in out:
            raise ValueError(f"{entry.path}: id {view_id} is used by two images (also "
                             f"{out[view_id]})")
        out[view_id] = Path(entry.path)
    if not out:
        raise ValueError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return out


def _cam_files(cam_dir: Path) -> dict[int, Path]:
    with os.scandir(cam_dir) as entries:
        return {int(m.group(1)): Path(e.path) for e in entries if (m := _CAM_RE.match(e.name))}


def _view_names(root: Path, ids: list[int], images: dict[int, Path]) -> dict[int, str]:
    """{id: view name}: the image stem, or the original name recorded in ``view_names.json``."""
    names = {i: images[i].stem for i in ids}
    names_path = root / NAMES_FILE
    if names_path.is_file():
        try:
            recorded = json.loads(names_path.read_text())
            if not isinstance(recorded, dict):
                raise ValueError("not an object")
        except ValueError as exc:
            raise ValueError(f"{names_path}: expected a JSON object {{image stem: view name}}") \
                from exc
        names.update({i: str(recorded[images[i].stem]) for i in ids if images[i].stem in recorded})
        for name in names.values():
            if not name or name in (".", "..") or any(c in name for c in "/\\\x00"):
                raise ValueError(f"{names_path}: view name {name!r} is not a plain file name "
                                 "(views name output files); expected no '/', '\\' or '..'")
    if len(set(names.values())) != len(names):
        raise ValueError(f"{names_path}: view names must be unique")
    return names


def read_mvsnet_layout(root: str | Path, layout: MVSNetLayout = MVSNET) -> Scene:
    """Read a scene in ``layout`` (MVSNET or BLENDEDMVS) with cameras, ranges and neighbours."""
    root = Path(root)
    images = _image_files(root, layout)
    cams = _cam_files(root / layout.cam_dir)
    missing = [i for i in images if i not in cams]
    if missing:
        raise ValueError(f"{root / layout.cam_dir}: no cam file for image(s) "
                         + ", ".join(str(images[i].name) for i in missing[:5])
                         + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
                         + f" (expected e.g. {images[missing[0]].stem}_cam.txt)")
    ids = list(images)
    names = _view_names(root, ids, images)
    ids.sort(key=lambda i: names[i])
    index_of_id = {view_id: k for k, view_id in enumerate(ids)}

    pair_path = next(root / p for p in layout.pair_files if (root / p).is_file())
    pairs = read_pair_file(pair_path)
    for ref, srcs in pairs.items():
        for view_id in [ref] + [s for s, _ in srcs]:
            if view_id not in index_of_id:
                raise ValueError(f"{pair_path}: view id {view_id} (in the entry of view {ref}) "
                                 f"has no image in {root / layout.image_dir}")

    views = []
    for view_id, cam in zip(ids, read_cam_files([cams[i] for i in ids])):
        width, height = image_size(images[view_id])
        cx, cy = cam.K[0, 2], cam.K[1, 2]
        if not (0 <= cx <= width and 0 <= cy <= height):
            raise ValueError(f"{cams[view_id]}: field 'intrinsic' puts the principal point at "
                             f"({cx:g}, {cy:g}), outside the {width}x{height} px image "
                             f"{images[view_id].name}; expected the intrinsics of this image "
                             "(scale K with the image when resizing it)")
        gt = None
        if layout.depth_gt_dir is not None:
            candidate = root / layout.depth_gt_dir / f"{images[view_id].stem}.pfm"
            gt = candidate if candidate.is_file() else None
        neighbors = tuple((index_of_id[s], score) for s, score in pairs.get(view_id, ()))
        views.append(View(name=names[view_id], image_path=images[view_id], width=width,
                          height=height, K=cam.K, cam_from_world=cam.cam_from_world,
                          depth_min=cam.depth_min, depth_max=cam.depth_max,
                          neighbors=neighbors, depth_gt_path=gt))
    return Scene(root=root, layout=layout.name, views=tuple(views))
