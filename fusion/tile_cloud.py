"""A tile's fused cloud from the points of its views: pure array functions (no store, no files).

Convention: points arrive per view in pixel order (``fusion.backproject.view_points``). Every
point carries a merge key ``view << 32 | pixel index`` (int64), so a tile's cloud comes out in
key order, and merging tiles in key order gives the same cloud whatever the tiling
(``pipeline.io.ply_merge``). ``view`` is the reference view a point came from (provenance); a
voxel's point takes the key, and so the view, of its first point.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from fusion.backproject import ViewPoints
from fusion.voxel import VoxelGroups


def merge_keys(view: int, pixel_index: np.ndarray) -> np.ndarray:
    """(P,) int64 keys ``view << 32 | pixel`` of view ``view``'s pixels."""
    return (np.int64(view) << 32) | np.asarray(pixel_index, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class TileCloud:
    """Points of a tile, rows aligned (N points), in ascending ``keys``.

    Fields: ``points`` (N, 3) float64 world; ``colors`` (N, 3) uint8 or None; ``normals``
    (N, 3) float32 unit or None; ``c_geo`` (N,) float32; ``num_consistent`` (N,) int32;
    ``keys`` (N,) int64 merge keys.
    """

    points: np.ndarray
    colors: np.ndarray | None
    normals: np.ndarray | None
    c_geo: np.ndarray
    num_consistent: np.ndarray
    keys: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    @property
    def view(self) -> np.ndarray:
        """(N,) int32 index of the reference view of each point."""
        return (self.keys >> 32).astype(np.int32)

    @classmethod
    def empty(cls, colors: bool, normals: bool) -> "TileCloud":
        return cls(np.zeros((0, 3)), np.zeros((0, 3), np.uint8) if colors else None,
                   np.zeros((0, 3), np.float32) if normals else None, np.zeros(0, np.float32),
                   np.zeros(0, np.int32), np.zeros(0, np.int64))

    def take(self, rows: np.ndarray) -> "TileCloud":
        """The cloud of ``rows`` (an index or a boolean mask)."""
        return replace(self, points=self.points[rows], c_geo=self.c_geo[rows],
                       num_consistent=self.num_consistent[rows], keys=self.keys[rows],
                       colors=None if self.colors is None else self.colors[rows],
                       normals=None if self.normals is None else self.normals[rows])


def view_part(vp: ViewPoints, view: int, keep: np.ndarray) -> TileCloud:
    """The points of one view (``vp``, from ``view_points``) that a tile keeps, ``keep`` (P,)
    bool, as a ``TileCloud``."""
    return TileCloud(points=vp.points.numpy(), colors=None if vp.colors is None else vp.colors.numpy(),
                     normals=None if vp.normals is None else vp.normals.numpy(),
                     c_geo=vp.c_geo.numpy(), num_consistent=vp.num_consistent.numpy().astype(np.int32),
                     keys=merge_keys(view, vp.pixel_index.numpy())).take(np.asarray(keep, bool))


def concat(parts: Sequence[TileCloud], colors: bool, normals: bool) -> TileCloud:
    """The parts (views in ascending order) as one cloud; empty without parts."""
    if not parts:
        return TileCloud.empty(colors, normals)

    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if values[0] is None else np.concatenate(values)

    return TileCloud(*(cat(name) for name in ("points", "colors", "normals", "c_geo",
                                              "num_consistent", "keys")))


def voxel_average(cloud: TileCloud, voxels: np.ndarray) -> TileCloud:
    """One point per voxel (``voxels`` (N, 3) int64, the voxel of each point): mean position,
    colour and confidence, the renormalised mean normal and the largest ``num_consistent``;
    ordered by the voxel's smallest key, which it keeps."""
    if not len(cloud):
        return cloud
    groups = VoxelGroups.of(voxels)
    first = np.full(len(groups), np.iinfo(np.int64).max)
    np.minimum.at(first, groups.inverse, cloud.keys)
    normals = None
    if cloud.normals is not None:
        normals = groups.mean(cloud.normals)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = (normals / np.where(length > 0, length, 1.0)).astype(np.float32)
    averaged = TileCloud(
        points=groups.mean(cloud.points),
        colors=None if cloud.colors is None else np.rint(groups.mean(cloud.colors)).astype(np.uint8),
        normals=normals, c_geo=groups.mean(cloud.c_geo).astype(np.float32),
        num_consistent=groups.max(cloud.num_consistent), keys=first)
    return averaged.take(np.argsort(first, kind="stable"))
