"""The one scene model every reader produces and every stage consumes.

Convention:
    ``cam_from_world`` is a (4, 4) float64 rigid transform with OpenCV camera axes (x right,
    y down, z forward). ``K`` is (3, 3) float64 with integer pixel centres (MVSNet's
    convention): pixel (x, y) is the ray ``K^-1 (x, y, 1)`` and the upper-left pixel's centre is
    (0, 0). Depth is the camera z coordinate, in scene units. Readers convert every input
    format into this convention once, at the boundary.

Scene coordinates ("world" in every name) are the file's coordinates minus
``Scene.world_offset``, a whole number of kilometres that ``recentred`` takes out of scenes far
from the origin (UTM eastings of 500 km, say), so that float32 camera and point arithmetic keeps
millimetres; outputs in file coordinates add it back in float64.

A ``View`` describes the image *as the network sees it*: ``width`` x ``height`` and ``K`` already
include any resize and crop (``ImageTransform``) applied when the image is read.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

# Scenes whose camera centroid lies farther than this from the origin are recentred.
RECENTRE_ABOVE_M = 10_000.0


@dataclass(frozen=True)
class ImageTransform:
    """Resize the file's image to ``resized_size`` then crop ``size`` at ``crop_origin``.

    Sizes are (width, height) in pixels; ``crop_origin`` is the (x, y) of the crop's upper-left
    pixel in the resized image.
    """

    source_size: tuple[int, int]
    resized_size: tuple[int, int]
    crop_origin: tuple[int, int]
    size: tuple[int, int]

    @property
    def is_identity(self) -> bool:
        """True when reading applies neither resize nor crop."""
        return self.source_size == self.resized_size == self.size and self.crop_origin == (0, 0)


@dataclass(frozen=True, eq=False)
class View:
    """One calibrated image of a scene.

    Fields:
        name: the image file stem (``00000012``), unique in the scene.
        image_path: the image file.
        width, height: pixel size at which the image is read (after ``transform``).
        K: (3, 3) float64 intrinsics for that size, integer pixel centres.
        cam_from_world: (4, 4) float64 world-to-camera transform, OpenCV axes.
        depth_min, depth_max: depth range to search, scene units (None when unknown).
        neighbors: ranked source views as (view index in ``Scene.views``, score), best first.
        depth_gt_path: optional ground-truth depth map (PFM), same pixel grid as the file image.
        transform: resize + crop applied when reading image and ground truth.
    """

    name: str
    image_path: Path
    width: int
    height: int
    K: np.ndarray
    cam_from_world: np.ndarray
    depth_min: float | None = None
    depth_max: float | None = None
    neighbors: tuple[tuple[int, float], ...] = ()
    depth_gt_path: Path | None = None
    transform: ImageTransform | None = None

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        T = np.asarray(self.cam_from_world, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"view {self.name}: K must be 3x3, got shape {K.shape}")
        if T.shape != (4, 4):
            raise ValueError(f"view {self.name}: cam_from_world must be 4x4, got shape {T.shape}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "cam_from_world", T)

    @property
    def world_from_cam(self) -> np.ndarray:
        """(4, 4) inverse of ``cam_from_world``."""
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center_world(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.world_from_cam[:3, 3]

    @property
    def proj(self) -> np.ndarray:
        """(4, 4) pixel-from-world projection ``[K @ [R|t]; 0 0 0 1]`` (MVSNet's form)."""
        out = np.eye(4)
        out[:3, :4] = self.K @ self.cam_from_world[:3, :4]
        return out

    def with_(self, **changes) -> "View":
        """A copy with some fields replaced."""
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class Scene:
    """An ordered set of views plus where it came from.

    ``layout`` names the reader that produced it ("blendedmvs", "mvsnet", "colmap").
    ``sparse_points_world`` optionally holds (P, 3) sparse points (COLMAP) for range/selection.
    ``world_offset`` (3,) float64: file coordinates = scene coordinates + this (see the module
    docstring; zeros unless ``recentred`` moved the scene or the files record an offset).
    ``crs``: the CRS the file coordinates are in when the scene's files say so (a ``d2hc sfm``
    workspace georeferenced from GPS), else None.
    """

    root: Path
    layout: str
    views: tuple[View, ...]
    sparse_points_world: np.ndarray | None = field(default=None, repr=False)
    world_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    crs: str | None = None

    def __post_init__(self) -> None:
        offset = np.asarray(self.world_offset, dtype=np.float64)
        if offset.shape != (3,) or not np.isfinite(offset).all():
            raise ValueError(f"scene {self.root}: world_offset must be 3 finite numbers, "
                             f"got {self.world_offset!r}")
        object.__setattr__(self, "world_offset", offset)

    def largest_view_size(self) -> tuple[int, int]:
        """(width, height) of the view with the most pixels."""
        return max(((v.width, v.height) for v in self.views), key=lambda s: s[0] * s[1])

    def __len__(self) -> int:
        return len(self.views)

    def index_of(self, name: str) -> int:
        """Index of the view whose image stem is ``name``; KeyError naming the scene otherwise."""
        for i, view in enumerate(self.views):
            if view.name == name:
                return i
        raise KeyError(f"scene {self.root}: no view named {name!r} "
                       f"(names look like {self.views[0].name!r})" if self.views else
                       f"scene {self.root} has no views")

    def neighbor_indices(self, index: int, max_neighbors: int | None = None) -> list[int]:
        """Source view indices of view ``index``, best first, at most ``max_neighbors``."""
        ids = [j for j, _ in self.views[index].neighbors]
        return ids if max_neighbors is None else ids[:max_neighbors]

    def with_views(self, views) -> "Scene":
        """A copy with ``views`` replaced."""
        return replace(self, views=tuple(views))

    def file_cam_from_world(self, index: int) -> np.ndarray:
        """(4, 4) cam_from_world of view ``index`` in file coordinates (undoes ``recentred``:
        t = t' - R world_offset)."""
        T = self.views[index].cam_from_world.copy()
        T[:3, 3] = T[:3, 3] - T[:3, :3] @ self.world_offset
        return T

    def to_file_coordinates(self, points_world: np.ndarray) -> np.ndarray:
        """(..., 3) scene points -> (..., 3) float64 file coordinates (adds ``world_offset``)."""
        return np.asarray(points_world, dtype=np.float64) + self.world_offset

    def recentred(self, max_abs_m: float = RECENTRE_ABOVE_M) -> "Scene":
        """This scene moved by a whole number of kilometres when its camera centroid lies
        farther than ``max_abs_m`` from the origin along some axis (else itself).

        The shift ``s`` joins ``world_offset``; each ``cam_from_world`` becomes
        ``cam_from_world @ translate(s)`` (t' = t + R s, in float64) and the sparse points move
        by -s. Depth, the images and the pairs are unchanged.
        """
        if not self.views:
            return self
        cams = np.stack([v.cam_from_world for v in self.views])      # centres -R^T t, at once
        centroid = -np.einsum("vji,vj->vi", cams[:, :3, :3], cams[:, :3, 3]).mean(axis=0)
        if np.abs(centroid).max() <= max_abs_m:
            return self
        shift = np.round(centroid / 1000.0) * 1000.0
        views = []
        for view in self.views:
            T = view.cam_from_world.copy()
            T[:3, 3] = T[:3, 3] + T[:3, :3] @ shift
            views.append(view.with_(cam_from_world=T))
        sparse = None if self.sparse_points_world is None else self.sparse_points_world - shift
        return replace(self, views=tuple(views), sparse_points_world=sparse,
                       world_offset=self.world_offset + shift)
