"""Voxel averaging of points on a grid fixed in a given frame, so that any split of the points
(tiles) averages each voxel the same way as the whole cloud would.

Convention:
    Points come as (P, 3) coordinates in the frame the grid is aligned with (the ground frame
    of ``tiling.ground``: u, v horizontal, w up). Voxel ``(i, j, k)`` is the half-open cube
    ``[i s, (i + 1) s) x [j s, (j + 1) s) x [k s, (k + 1) s)`` of side ``s``: the grid's
    origin is the frame's origin, never the data's bounding box (open3d's voxel_down_sample
    aligns with the data, so two tiles would cut the same voxel differently). Its centre is
    ``(index + 0.5) s``.

Sums run in the order of the input points (``np.bincount``), so a voxel whose points arrive
in the same relative order gives the same bits, whatever other points come with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def voxel_index(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(P, 3) points -> (P, 3) int64 voxel indices ``floor(p / voxel_size)``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"voxel_index: points must be (P, 3), got {points.shape}")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_index: voxel_size must be a positive number, got {voxel_size!r}")
    if not np.isfinite(points).all():
        raise ValueError("voxel_index: points must be finite")
    return np.floor(points / voxel_size).astype(np.int64)


def voxel_centres(index: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) int64 voxel indices -> (N, 3) float64 voxel centres."""
    return (np.asarray(index, dtype=np.float64) + 0.5) * voxel_size


@dataclass(frozen=True, eq=False)
class VoxelGroups:
    """Points grouped by voxel.

    Fields: ``index`` (N, 3) int64 distinct voxels, in lexicographic order; ``inverse`` (P,)
    int64 voxel of each point (row of ``index``); ``counts`` (N,) int64 points per voxel.
    """

    index: np.ndarray
    inverse: np.ndarray
    counts: np.ndarray

    @classmethod
    def of(cls, index: np.ndarray) -> "VoxelGroups":
        """Group points by their (P, 3) int64 voxel indices."""
        index = np.asarray(index, dtype=np.int64)
        if index.ndim != 2 or index.shape[1] != 3:
            raise ValueError(f"VoxelGroups.of: index must be (P, 3), got {index.shape}")
        if len(index) == 0:
            return cls(np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
        order = np.lexsort((index[:, 2], index[:, 1], index[:, 0]))
        ordered = index[order]
        starts = np.concatenate([[True], (ordered[1:] != ordered[:-1]).any(axis=1)])
        group_of_ordered = np.cumsum(starts) - 1
        inverse = np.empty(len(index), dtype=np.int64)
        inverse[order] = group_of_ordered
        counts = np.bincount(group_of_ordered)
        return cls(ordered[starts], inverse, counts.astype(np.int64))

    def __len__(self) -> int:
        return len(self.index)

    def mean(self, values: np.ndarray) -> np.ndarray:
        """Per-voxel mean of (P,) or (P, C) values, float64 (N,) or (N, C)."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape[0] != len(self.inverse):
            raise ValueError(f"VoxelGroups.mean: expected {len(self.inverse)} rows, "
                             f"got {values.shape[0]}")
        flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
        sums = np.stack([np.bincount(self.inverse, weights=flat[:, c], minlength=len(self))
                         for c in range(flat.shape[1])], axis=1)
        return (sums / self.counts[:, None]).reshape((len(self),) + values.shape[1:])

    def max(self, values: np.ndarray) -> np.ndarray:
        """Per-voxel maximum of (P,) values, in their dtype."""
        values = np.asarray(values)
        if values.shape != self.inverse.shape:
            raise ValueError(f"VoxelGroups.max: expected ({len(self.inverse)},) values, "
                             f"got {values.shape}")
        out = np.full(len(self), np.iinfo(values.dtype).min if values.dtype.kind in "iu"
                      else -np.inf, dtype=values.dtype)
        np.maximum.at(out, self.inverse, values)
        return out
