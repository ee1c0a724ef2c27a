"""Reader for a COLMAP sparse model (``.bin`` or ``.txt``, via ``pycolmap.Reconstruction``).

Accepted folders: one holding ``sparse/`` or ``sparse/0/`` (the model) and ``images/``; or the
model folder itself, with ``images/`` inside it, beside it, or one level further up.

Convention: COLMAP poses are already world-to-camera with OpenCV axes; its pixel centres are at
+0.5 (upper-left pixel centre (0.5, 0.5)), so ``cx_ours = cx_colmap - 0.5`` (cy likewise).
Cameras other than PINHOLE / SIMPLE_PINHOLE are undistorted first with
``pycolmap.undistort_images`` into ``work_dir/undistorted`` (reused on reruns once complete);
without a ``work_dir`` such a model is an error, never read as if undistorted.
View names are the image names without extension, ``/`` replaced by ``_``. Neighbours and depth
ranges come from the sparse points (``pipeline.scene.view_selection``). A ``d2hc sfm`` workspace's
georeference (``d2hc_sfm.json``) sets ``Scene.crs`` and ``Scene.world_offset``.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from pathlib import Path, PurePosixPath

import numpy as np

from pipeline.io.atomic import write_text_atomic
from pipeline.pycolmap_import import pycolmap
from pipeline.scene import Scene, View
from pipeline.sfm.workspace import read_georeference
from pipeline.scene.view_selection import (DEPTH_RANGE_MARGIN, depth_ranges_from_points,
                                           select_views)

log = logging.getLogger(__name__)

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
UNDISTORTED_DIR = "undistorted"
_MARKER = "d2hc_undistorted.json"


def _is_model_dir(path: Path) -> bool:
    return any((path / f"cameras{ext}").is_file() and (path / f"images{ext}").is_file()
               for ext in (".bin", ".txt"))


def find_colmap_model(root: Path) -> tuple[Path, Path | None] | None:
    """(model folder, image folder or None) under ``root``, or None when there is no model."""
    candidates = (root, root / "sparse", root / "sparse" / "0")
    model_dir = next((p for p in candidates if _is_model_dir(p)), None)
    if model_dir is None:
        return None
    image_dirs = (model_dir / "images", root / "images", model_dir.parent / "images",
                  model_dir.parent.parent / "images")
    return model_dir, next((d for d in image_dirs if d.is_dir()), None)


def describe_camera(camera: pycolmap.Camera) -> str:
    """``MODEL WxH (params...)`` of a COLMAP camera, for messages."""
    params = ", ".join(f"{p:g}" for p in camera.params)
    return f"{camera.model.name} {camera.width}x{camera.height} ({params})"


class DistortedModelError(ValueError):
    """A COLMAP model with lens distortion read without a folder to undistort it into; carries
    the model read (``reconstruction``) for whoever only inspects it."""

    def __init__(self, model_dir: Path, distorted: list[tuple[int, str]],
                 reconstruction: pycolmap.Reconstruction, message: str):
        super().__init__(message)
        self.model_dir, self.distorted, self.reconstruction = model_dir, distorted, reconstruction


def _load(model_dir: Path) -> pycolmap.Reconstruction:
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError) as exc:
        _check_camera_models(model_dir)
        raise ValueError(f"{model_dir}: cannot read the COLMAP model ({exc})") from exc
    if all((model_dir / f"{part}{ext}").is_file() for part in ("cameras", "images")
           for ext in (".bin", ".txt")):
        _check_bin_and_txt_agree(model_dir, rec)
    return rec


def _check_camera_models(model_dir: Path) -> None:
    """Name the line of cameras.txt whose camera model COLMAP does not know, if there is one."""
    path = model_dir / "cameras.txt"
    if (model_dir / "cameras.bin").is_file() or not path.is_file():
        return
    known = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        fields = line.split()
        if fields and not line.startswith("#") and len(fields) > 1 and fields[1] not in known:
            raise ValueError(f"{path} line {number}: camera model {fields[1]!r} is not a COLMAP "
                             f"camera model; expected one of {', '.join(known)}")


def _check_bin_and_txt_agree(model_dir: Path, binary: pycolmap.Reconstruction) -> None:
    """A folder with both a .bin and a .txt model: refuse it unless they hold the same images
    and poses (pycolmap reads the .bin; a stale .txt beside it would mislead whoever reads it)."""
    text = pycolmap.Reconstruction()
    try:
        text.read_text(str(model_dir))
    except (ValueError, RuntimeError) as exc:
        raise ValueError(f"{model_dir}: holds a .bin and a .txt model, and the .txt one cannot be "
                         f"read ({exc}); keep one of them") from exc

    def poses(rec):
        return {img.name: img.cam_from_world().matrix() for img in rec.images.values()
                if img.has_pose}

    a, b = poses(binary), poses(text)
    differ = sorted(set(a) ^ set(b)) or sorted(n for n in a if not np.allclose(a[n], b[n],
                                                                             atol=1e-6))
    if differ:
        raise ValueError(f"{model_dir}: the .bin and .txt models disagree ({len(a)} and {len(b)} "
                         f"registered images; first difference: image {differ[0]!r}); keep the one "
                         "that is current and remove the other")
    ca, cb = binary.cameras, text.cameras
    differ = sorted(set(ca) ^ set(cb)) or sorted(
        i for i in ca if (ca[i].model, ca[i].width, ca[i].height) != (cb[i].model, cb[i].width,
                                                                     cb[i].height)
        or not np.allclose(ca[i].params, cb[i].params, atol=1e-6))
    if differ:
        i = differ[0]

        def show(cams):
            return describe_camera(cams[i]) if i in cams else "absent"

        raise ValueError(f"{model_dir}: the .bin and .txt models disagree on camera {i} "
                         f"(cameras.bin: {show(ca)}, cameras.txt: {show(cb)}); keep the one "
                         "that is current and remove the other")


def _check_image_names(model_dir: Path, image_dir: Path, names: list[str]) -> None:
    """Every registered image is a file inside ``image_dir``: no absolute names, no '..'."""
    for name in names:
        parts = PurePosixPath(name).parts
        if PurePosixPath(name).is_absolute() or ".." in parts or "\\" in name or "\x00" in name:
            raise ValueError(f"{model_dir}: image name {name!r} points outside the image folder "
                             f"{image_dir}; expected a path relative to it")
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise ValueError(f"{image_dir}: {len(missing)} registered image(s) of {model_dir} are not "
                         f"there, e.g. {missing[0]!r}; expected every image of the model")


def _undistort(model_dir: Path, image_dir: Path, work_dir: Path) -> tuple[Path, Path]:
    """Undistorted (model folder, image folder) in ``work_dir``, made once per source model."""
    out = Path(work_dir) / UNDISTORTED_DIR
    source = {"model": str(model_dir.resolve()), "images": str(image_dir.resolve())}
    marker = out / _MARKER
    try:
        done = json.loads(marker.read_text()) == source
    except (OSError, ValueError):  # absent, or cut short by a crash: undistort (again)
        done = False
    if not done:
        log.info("undistorting the images of %s into %s", model_dir, out)
        out.mkdir(parents=True, exist_ok=True)
        marker.unlink(missing_ok=True)  # a crash from here on leaves no stale "done" record
        try:
            pycolmap.undistort_images(str(out), str(model_dir), str(image_dir))
        except (ValueError, RuntimeError) as exc:
            raise ValueError(f"{model_dir}: undistorting into {out} failed ({exc})") from exc
        write_text_atomic(marker, json.dumps(source))
    return out / "sparse", out / "images"


def _view_name(image_name: str) -> str:
    return str(PurePosixPath(image_name).with_suffix("")).replace("/", "_")


def _observations(rec: pycolmap.Reconstruction, view_of_image: dict[int, int]):
    """(points (P, 3) in point-id order, point_idx (M,), view_idx (M,)) over registered views."""
    xyz, point_idx, view_idx = [], [], []
    for k, (_, point) in enumerate(sorted(rec.points3D.items(), key=lambda item: item[0])):
        xyz.append(point.xyz)
        views = [view_of_image[e.image_id] for e in point.track.elements
                 if e.image_id in view_of_image]
        view_idx.extend(views)
        point_idx.extend([k] * len(views))
    points = np.array(xyz, dtype=np.float64).reshape(-1, 3)
    return points, np.array(point_idx, dtype=np.int64), np.array(view_idx, dtype=np.int64)


def read_colmap(root: str | Path, work_dir: str | Path | None = None,
                num_neighbors: int = 10, depth_margin: float = DEPTH_RANGE_MARGIN) -> Scene:
    """Read a COLMAP model into a Scene (undistorting into ``work_dir`` when needed); each
    view's depth range is its sparse points' 1-99% depths widened by ``depth_margin``
    (``depth_ranges_from_points``)."""
    root = Path(root)
    found = find_colmap_model(root)
    if found is None:
        raise ValueError(f"{root}: no COLMAP model (cameras.bin|txt + images.bin|txt) in it, "
                         "in sparse/ or in sparse/0/")
    model_dir, image_dir = found
    if image_dir is None:
        raise ValueError(f"{model_dir}: COLMAP model found but no images/ folder in it, "
                         f"in {root} or beside the model")
    rec = _load(model_dir)
    flat = sorted((cam_id, cam.model.name) for cam_id, cam in rec.cameras.items()
                  if not cam.is_perspective())
    if flat:
        raise ValueError(f"{model_dir}: camera {flat[0][0]} is {flat[0][1]}, not a perspective "
                         "camera, and cannot be undistorted to a pinhole one; expected PINHOLE, "
                         "SIMPLE_PINHOLE or a lens model COLMAP undistorts (OPENCV, RADIAL, "
                         "OPENCV_FISHEYE, ...)")
    distorted = sorted((cam_id, cam.model.name) for cam_id, cam in rec.cameras.items()
                       if cam.model.name not in PINHOLE_MODELS)
    _check_image_names(model_dir, image_dir,
                       [img.name for img in rec.images.values() if img.has_pose])
    if distorted:
        if work_dir is None:
            listed = ", ".join(f"{i} ({m})" for i, m in distorted[:5])
            raise DistortedModelError(
                model_dir, distorted, rec, f"{model_dir}: camera(s) {listed} have lens distortion; MVS "
                "needs undistorted images: pass work_dir (CLI: --work-dir DIR), where undistorted "
                "images and model will be written")
        model_dir, image_dir = _undistort(model_dir, image_dir, Path(work_dir))
        rec = _load(model_dir)

    images = sorted((img for img in rec.images.values() if img.has_pose),
                    key=lambda img: _view_name(img.name))
    if not images:
        raise ValueError(f"{model_dir}: the COLMAP model has no registered images")
    names = [_view_name(img.name) for img in images]
    clashes = sorted(n for n, count in Counter(names).items() if count > 1)
    if clashes:
        raise ValueError(f"{model_dir}: image names collide as view names {clashes[:5]} once "
                         "extensions are dropped and '/' becomes '_'; rename the images")
    view_of_image = {img.image_id: k for k, img in enumerate(images)}
    cams_from_world = np.tile(np.eye(4), (len(images), 1, 1))
    for k, img in enumerate(images):
        cams_from_world[k, :3, :4] = img.cam_from_world().matrix()
    points, point_idx, view_idx = _observations(rec, view_of_image)
    centers = -np.einsum("vji,vj->vi", cams_from_world[:, :3, :3], cams_from_world[:, :3, 3])
    neighbors = select_views(points, point_idx, view_idx, centers, num_neighbors)
    ranges = depth_ranges_from_points(points, point_idx, view_idx, cams_from_world,
                                      margin=depth_margin)

    views = []
    for k, img in enumerate(images):
        camera = rec.cameras[img.camera_id]
        K = np.array(camera.calibration_matrix(), dtype=np.float64)
        K[:2, 2] -= 0.5  # COLMAP pixel centres are at +0.5
        lo, hi = ranges[k]
        views.append(View(name=names[k], image_path=image_dir / img.name, width=camera.width,
                          height=camera.height, K=K, cam_from_world=cams_from_world[k],
                          depth_min=None if np.isnan(lo) else float(lo),
                          depth_max=None if np.isnan(hi) else float(hi),
                          neighbors=tuple(neighbors[k])))
    georef = read_georeference(root)   # a d2hc sfm workspace: model + offset = CRS coordinates
    if georef is None:
        return Scene(root=root, layout="colmap", views=tuple(views), sparse_points_world=points)
    return Scene(root=root, layout="colmap", views=tuple(views), sparse_points_world=points,
                 world_offset=georef.offset, crs=georef.crs)
