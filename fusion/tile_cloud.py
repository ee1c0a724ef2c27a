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
from fusion.voxel import VoxelGroups, voxel_centres, voxel_index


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


class TileAssembler:
    """The clouds of several tiles of one grid, filled view after view: each view is
    back-projected once (``fusion.backproject.view_points``) and its points are split among
    the tiles by ownership.

    Ownership: a point belongs to the tile whose core holds it (``grid.tile_of_points``); with
    voxels (``voxel_size_m``) to the tile whose core holds its voxel's centre (the voxel index
    of ``fusion.voxel.voxel_index`` in the ground frame), and each voxel becomes one point
    (``voxel_average``). So tiles hold no point twice and merged tiles have no seam.

    ``grid``: a ``tiling.TileGrid``; ``tiles``: the flat indices of the tiles to fill. Views
    must be added in ascending order (the merge-key order of each tile's cloud).
    """

    def __init__(self, grid, tiles, voxel_size_m: float | None, colors: bool, normals: bool):
        self.grid, self.voxel_size_m = grid, voxel_size_m
        self.colors, self.normals = colors, normals
        self._parts: dict[int, list[TileCloud]] = {int(t): [] for t in tiles}
        self._voxels: dict[int, list[np.ndarray]] = {int(t): [] for t in tiles}

    def owners(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """((P,) int64 owning tile of each of (P, 3) world ``points``, (P, 3) int64 voxel of
        each point or None without voxels)."""
        if self.voxel_size_m is None:
            return self.grid.tile_of_points(points), None
        cells = voxel_index(self.grid.frame.to_ground(points), self.voxel_size_m)
        centres = voxel_centres(cells, self.voxel_size_m)
        return self.grid.tile_of_uv(centres[:, :2]), cells

    def add_view(self, vp: ViewPoints, view: int, tiles) -> None:
        """Give each of ``tiles`` (flat indices this assembler fills) the points of view
        ``view`` (``vp``) that it owns."""
        owner, cells = self.owners(vp.points.numpy())
        for tile in tiles:
            keep = owner == tile
            self._parts[int(tile)].append(view_part(vp, view, keep))
            if cells is not None:
                self._voxels[int(tile)].append(cells[keep])

    def cloud(self, tile: int) -> TileCloud:
        """The cloud of ``tile``: its points in merge-key order, one per voxel with voxels."""
        cloud = concat(self._parts[int(tile)], self.colors, self.normals)
        voxels = self._voxels[int(tile)]
        if self.voxel_size_m is not None and voxels:
            cloud = voxel_average(cloud, np.concatenate(voxels))
        return cloud
