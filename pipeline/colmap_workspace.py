"""Export depth maps into a COLMAP dense workspace, so COLMAP's ``stereo_fusion`` can fuse them.

Layout written (what ``pycolmap.stereo_fusion(output, workspace, "COLMAP", input_type=
"geometric")`` reads)::

    images/NAME.png                              colour image at the depth map's size
    sparse/cameras.bin images.bin points3D.bin   PINHOLE cameras, poses, sparse tracks
    stereo/depth_maps/NAME.png.geometric.bin     float32 depth, 0 = none
    stereo/normal_maps/NAME.png.geometric.bin    float32 camera-frame unit normals
    stereo/fusion.cfg                            the image names to fuse, one per line
    stereo/patch-match.cfg                       each image with ``__auto__, 20`` sources

COLMAP's array ``.bin`` format: a text header ``W&H&C&`` then float32 little-endian values with
the column index fastest, then the row, then the channel (column-major (W, H, C); channel
planes of row-major (H, W) images).

Convention: COLMAP's MVS stage indexes depth-map pixels by integer (col, row) against the
sparse model's K (pixel (col, row) is the ray ``K^-1 (col, row, 1)``), i.e. this project's
integer-centre convention. The cameras are therefore written with our K unchanged (no +0.5 on
cx, cy): COLMAP then back-projects every depth pixel exactly where ``fusion.backproject`` does.
The model is meant for the MVS stage only; its keypoints use the same K.

Sparse tracks: COLMAP picks the views to compare a pixel with from the sparse points two images
share. Points are sampled from each depth map, projected into every view, and an image joins a
point's track where the point lands inside it and its depth map agrees within
``track_rel_depth``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.image_io import write_image
from pipeline.io.atomic import atomic_folder, atomic_write, write_text_atomic
from pipeline.pycolmap_import import pycolmap
from pipeline.scene import View

STEREO = "stereo"
INPUT_TYPE = "geometric"


def write_colmap_array(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a (H, W) or (H, W, C) array in COLMAP's ``.bin`` array format (float32)."""
    array = np.asarray(array, dtype="<f4")
    if array.ndim == 2:
        array = array[..., None]
    if array.ndim != 3:
        raise ValueError(f"{path}: COLMAP arrays are (H, W) or (H, W, C), got {array.shape}")
    height, width, channels = array.shape
    with atomic_write(path) as f:
        f.write(f"{width}&{height}&{channels}&".encode())
        f.write(np.ascontiguousarray(array.transpose(2, 0, 1)).tobytes())


def read_colmap_array(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP ``.bin`` array into (H, W) (one channel) or (H, W, C) float32."""
    path = Path(path)
    data = path.read_bytes()
    fields, offset = [], 0
    for _ in range(3):
        end = data.find(b"&", offset)
        if end < 0:
            raise ValueError(f"{path}: not a COLMAP array (header 'W&H&C&' missing)")
        fields.append(int(data[offset:end]))
        offset = end + 1
    width, height, channels = fields
    values = np.frombuffer(data, dtype="<f4", offset=offset)
    if values.size != width * height * channels:
        raise ValueError(f"{path}: {values.size} floats, header says {width}x{height}x{channels}")
    array = values.reshape(channels, height, width).transpose(1, 2, 0)
    return np.array(array[..., 0] if channels == 1 else array, copy=True)


def image_file_name(view: View) -> str:
    """The workspace image name of ``view`` (depth and normal files append to it)."""
    return f"{view.name}.png"


def sparse_tracks(views: Sequence[View], depths: Sequence[np.ndarray], points_per_view: int,
                  rng: np.random.Generator, track_rel_depth: float = 0.01):
    """Sparse points with tracks: ``(points (P, 3), observations list of (view, x, y) arrays)``.

    Each view contributes up to ``points_per_view`` random pixels with depth; a point is
    observed by every view where it projects inside the image onto a pixel whose depth is
    within ``track_rel_depth`` of the point's depth there.
    """
    worlds = []
    for view, depth in zip(views, depths):
        ys, xs = np.nonzero(depth > 0)
        pick = rng.permutation(len(xs))[:points_per_view]
        pix = np.stack([xs[pick], ys[pick], np.ones(len(pick))]).astype(np.float64)
        cam = (np.linalg.inv(view.K) @ pix) * depth[ys[pick], xs[pick]]
        worlds.append((view.world_from_cam[:3, :3] @ cam).T + view.world_from_cam[:3, 3])
    points = np.concatenate(worlds) if worlds else np.zeros((0, 3))
    seen_by = []
    for j, (view, depth) in enumerate(zip(views, depths)):
        cam = points @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ view.K.T)[:, :2] / cam[:, 2:3]
        cols, rows = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        inside = (cam[:, 2] > 0) & (cols >= 0) & (cols < view.width) & (rows >= 0) & (
            rows < view.height)
        idx = np.flatnonzero(inside)
        map_depth = depth[rows[idx].astype(int), cols[idx].astype(int)]
        agree = np.abs(map_depth - cam[idx, 2]) <= track_rel_depth * cam[idx, 2]
        seen_by.append((idx[agree], uv[idx[agree]]))
    return points, seen_by


def write_dense_workspace(out_dir: str | os.PathLike, views: Sequence[View],
                          depths: Sequence[np.ndarray], normals: Sequence[np.ndarray],
                          images: Sequence[np.ndarray], points_per_view: int = 400,
                          seed: int = 0) -> Path:
    """Write a COLMAP dense workspace for the given per-view maps; returns ``out_dir``.

    Shapes per view i: ``depths[i]`` (H, W) (0 = no depth), ``normals[i]`` (H, W, 3) camera
    frame, ``images[i]`` (H, W, 3) uint8 RGB, with (H, W) = (views[i].height, views[i].width).
    """
    out = Path(out_dir)
    if not (len(views) == len(depths) == len(normals) == len(images)):
        raise ValueError(f"{out}: need one depth, normal map and image per view, got "
                         f"{len(views)} views, {len(depths)}, {len(normals)}, {len(images)}")
    for sub in ("images", f"{STEREO}/depth_maps", f"{STEREO}/normal_maps"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    names = []
    for i, (view, depth, normal, image) in enumerate(zip(views, depths, normals, images)):
        size = (view.height, view.width)
        if depth.shape != size or normal.shape != (*size, 3) or image.shape != (*size, 3):
            raise ValueError(f"{out}: view {view.name} is {view.width}x{view.height}, got depth "
                             f"{depth.shape}, normals {normal.shape}, image {image.shape}")
        name = image_file_name(view)
        names.append(name)
        write_image(out / "images" / name, image)
        write_colmap_array(out / STEREO / "depth_maps" / f"{name}.{INPUT_TYPE}.bin",
                           np.where(np.isfinite(depth) & (depth > 0), depth, 0))
        write_colmap_array(out / STEREO / "normal_maps" / f"{name}.{INPUT_TYPE}.bin", normal)
        fx, fy, cx, cy = view.K[0, 0], view.K[1, 1], view.K[0, 2], view.K[1, 2]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=view.width, height=view.height, params=[fx, fy, cx, cy],
            camera_id=i + 1))

    points, seen_by = sparse_tracks(views, depths, points_per_view, np.random.default_rng(seed))
    # (point, image, keypoint) triples grouped by point; pycolmap takes one track per call.
    point_of = np.concatenate([idx for idx, _ in seen_by])
    image_of = np.concatenate([np.full(len(idx), j) for j, (idx, _) in enumerate(seen_by)])
    keypoint_of = np.concatenate([np.arange(len(idx)) for idx, _ in seen_by])
    order = np.argsort(point_of, kind="stable")
    starts = np.searchsorted(point_of[order], np.arange(len(points) + 1))
    for j, view in enumerate(views):
        image = pycolmap.Image(name=names[j], keypoints=seen_by[j][1].astype(np.float64),
                               camera_id=j + 1, image_id=j + 1)
        R, t = view.cam_from_world[:3, :3], view.cam_from_world[:3, 3]
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    for p in np.flatnonzero(np.diff(starts) >= 2):
        rows = order[starts[p]:starts[p + 1]]
        track = pycolmap.Track()
        for j, k in zip(image_of[rows].tolist(), keypoint_of[rows].tolist()):
            track.add_element(j + 1, k)
        rec.add_point3D(points[p], track)
    with atomic_folder(out / "sparse") as sparse:
        rec.write_binary(str(sparse))
    write_text_atomic(out / STEREO / "fusion.cfg", "".join(f"{n}\n" for n in names))
    write_text_atomic(out / STEREO / "patch-match.cfg",
                      "".join(f"{n}\n__auto__, 20\n" for n in names))
    return out
