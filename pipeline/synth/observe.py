"""What the rendered views tell about the scene: tie points, visibility, depth ranges, GT points.

Convention:
    Cameras as in ``flight.Camera`` (OpenCV axes, integer pixel centres, depth = camera z).
    Depth maps are (H, W) float32 metres with 0 where there is no surface. A point is *seen* by
    a view when it projects inside the image, in front of the camera, and the view's depth at
    the nearest pixel agrees with the point's depth within a relative tolerance.
"""

from __future__ import annotations

import numpy as np

from pipeline.synth.flight import Camera

# Depth maps kept for visibility tests are subsampled to at most this many columns.
VISIBILITY_MAX_WIDTH = 256
# Voxel keys pack three 21-bit signed voxel coordinates into one int64.
_KEY_BITS = 21


def backproject(depth: np.ndarray, camera: Camera, pixels: np.ndarray | None = None) -> np.ndarray:
    """World points (N, 3) of flat pixel indices ``pixels`` (N,) (default: all with depth > 0)."""
    height, width = depth.shape
    flat = depth.ravel()
    if pixels is None:
        pixels = np.flatnonzero(flat > 0)
    y, x = np.divmod(pixels, width)
    rays = camera.pixel_rays_world(x.astype(np.float64), y.astype(np.float64))
    return camera.center_world + flat[pixels, None].astype(np.float64) * rays


def sample_pixels(depth: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``count`` distinct flat indices of pixels with a surface, uniformly at random."""
    valid = np.flatnonzero(depth.ravel() > 0)
    if valid.size <= count:
        return valid
    return np.sort(rng.choice(valid, count, replace=False))


def depth_range(depth: np.ndarray, percentiles: tuple[float, float], margin: float,
                fallback: tuple[float, float]) -> tuple[float, float]:
    """``(p_low * (1 - margin), p_high * (1 + margin))`` of the valid depths, or ``fallback``."""
    valid = depth[depth > 0]
    if valid.size == 0:
        return fallback
    lo, hi = np.percentile(valid, percentiles)
    return float(lo) * (1.0 - margin), float(hi) * (1.0 + margin)


class VisibilityIndex:
    """Per-view subsampled depth maps and ground extents, to find which views see which points."""

    def __init__(self, cameras: list[Camera], relative_tolerance: float):
        self.cameras = cameras
        self.tolerance = relative_tolerance
        self.depths: list[np.ndarray | None] = [None] * len(cameras)
        self.strides = [max(1, -(-c.width // VISIBILITY_MAX_WIDTH)) for c in cameras]
        self.boxes = np.full((len(cameras), 4), np.nan)  # x_min, y_min, x_max, y_max seen

    def add(self, index: int, depth: np.ndarray, points_world: np.ndarray) -> None:
        """Record view ``index``'s depth map and the world points (N, 3) it sees."""
        s = self.strides[index]
        self.depths[index] = depth[::s, ::s].copy()
        if len(points_world):
            self.boxes[index] = np.r_[points_world[:, :2].min(0), points_world[:, :2].max(0)]

    def observations(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(point_idx, view_idx) (M,) for every view that sees each of the points (P, 3)."""
        points_world = np.asarray(points_world, np.float64)
        order = np.argsort(points_world[:, 0], kind="stable")
        xs = points_world[order, 0]
        point_out, view_out = [], []
        for j, cam in enumerate(self.cameras):
            depth = self.depths[j]
            if depth is None or np.isnan(self.boxes[j, 0]):
                continue
            x0, y0, x1, y1 = self.boxes[j]
            cand = order[np.searchsorted(xs, x0, "left"):np.searchsorted(xs, x1, "right")]
            p = points_world[cand]
            cand = cand[(p[:, 1] >= y0) & (p[:, 1] <= y1)]
            seen = self._seen(j, points_world[cand])
            point_out.append(cand[seen])
            view_out.append(np.full(int(seen.sum()), j))
        if not point_out:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(point_out).astype(np.int64), np.concatenate(view_out).astype(np.int64)

    def _seen(self, j: int, points: np.ndarray) -> np.ndarray:
        cam, depth, s = self.cameras[j], self.depths[j], self.strides[j]
        cam_pts = points @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
        z = cam_pts[:, 2]
        front = z > 1e-6
        pix = cam_pts @ cam.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(front, pix[:, 0] / z, -1e9)
            v = np.where(front, pix[:, 1] / z, -1e9)
        col, row = np.rint(u / s).astype(np.int64), np.rint(v / s).astype(np.int64)
        rows, cols = depth.shape
        inside = front & (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        inside &= (u > -0.5) & (u < cam.width - 0.5) & (v > -0.5) & (v < cam.height - 0.5)
        found = np.zeros(len(points))
        found[inside] = depth[row[inside], col[inside]]
        return inside & (found > 0) & (np.abs(found - z) <= self.tolerance * z)


class VoxelSampler:
    """Keeps one point per cubic voxel (the first added), merging in batches to bound memory.

    When more than ``max_points`` voxels are occupied the voxel size doubles (keeping, per
    larger voxel, the first point of the smaller ones) until the cloud fits; ``voxel_m`` is the
    final size.
    """

    def __init__(self, voxel_m: float, origin: np.ndarray, max_points: int,
                 merge_every: int = 4_000_000):
        self.voxel_m = float(voxel_m)
        self.origin = np.asarray(origin, np.float64)
        self.max_points = max_points
        self.merge_every = merge_every
        self.points = np.zeros((0, 3), np.float32)
        self.colors = np.zeros((0, 3), np.uint8)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_count = 0

    def _key(self, points: np.ndarray) -> np.ndarray:
        ijk = np.floor((points - self.origin) / self.voxel_m).astype(np.int64)
        limit = 1 << (_KEY_BITS - 1)
        if ijk.size and (np.abs(ijk).max() >= limit):
            raise ValueError(f"ground-truth voxel grid too large: {self.voxel_m} m voxels over "
                             f"more than {limit} cells from the scene centre")
        ijk += limit
        return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]

    def add(self, points: np.ndarray, colors: np.ndarray) -> None:
        """Add (N, 3) world points with (N, 3) uint8 colours."""
        self._pending.append((points.astype(np.float32), colors))
        self._pending_count += len(points)
        if self._pending_count >= self.merge_every:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        points = np.concatenate([self.points] + [p for p, _ in self._pending])
        colors = np.concatenate([self.colors] + [c for _, c in self._pending])
        self._pending, self._pending_count = [], 0
        while True:
            _, first = np.unique(self._key(points.astype(np.float64)), return_index=True)
            points, colors = points[first], colors[first]
            if len(points) <= self.max_points:
                break
            self.voxel_m *= 2.0
        self.points, self.colors = points, colors

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (P, 3) float32, colours (P, 3) uint8), one per occupied voxel."""
        self._merge()
        return self.points, self.colors
