"""Ground frame of a scene: a rotation that makes (u, v) horizontal and w the height.

Convention:
    ``ground_from_world`` is a (3, 3) rotation whose rows are the ground axes u, v, w written in
    world coordinates; a world point ``p`` has ground coordinates
    ``ground_from_world @ (p - origin_world)``. w points up, away from the scene towards the
    cameras, and (u, v, w) is right-handed. The frame built from cameras puts ``origin_world``
    at the centroid of the camera centres, so ground points of a survey have w < 0. Cameras
    follow ``pipeline.scene``: ``cam_from_world`` (4, 4), OpenCV axes (x right, y down,
    z forward), so a camera looks along row 2 of its rotation and its image "up" is minus row 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

UpMethod = Literal["auto", "view_direction", "image_up"]

# A mean of unit vectors shorter than this says the cameras do not agree on a direction.
_MIN_MEAN_LENGTH = 0.1


@dataclass(frozen=True, eq=False)
class GroundFrame:
    """A rigid frame with horizontal (u, v) and height w.

    Fields:
        ground_from_world: (3, 3) float64 rotation, rows = u, v, w axes in world coordinates.
        origin_world: (3,) float64 world point that maps to ground (0, 0, 0).
    """

    ground_from_world: np.ndarray
    origin_world: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.ground_from_world, dtype=np.float64)
        o = np.asarray(self.origin_world, dtype=np.float64)
        if R.shape != (3, 3) or o.shape != (3,):
            raise ValueError(f"GroundFrame: expected a (3, 3) rotation and a (3,) origin, "
                             f"got {R.shape} and {o.shape}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("GroundFrame: ground_from_world must be a rotation (orthonormal, det +1)")
        object.__setattr__(self, "ground_from_world", R)
        object.__setattr__(self, "origin_world", o)

    @property
    def up_world(self) -> np.ndarray:
        """(3,) unit up axis (w) in world coordinates."""
        return self.ground_from_world[2]

    def to_ground(self, points_world: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) ground (u, v, w).

        Written as element-wise products rather than a BLAS matmul so that a point maps to the
        same bits whatever batch it is transformed in (bounds and tile membership agree):
        ``u_i = ((x - o_x) R_i0 + (y - o_y) R_i1) + (z - o_z) R_i2``, on contiguous columns
        (5x faster than broadcasting over the (..., 3) array, with the same bits).
        """
        p = np.asarray(points_world, dtype=np.float64)
        if p.shape[-1] != 3:
            raise ValueError(f"to_ground: points must have shape (..., 3), got {p.shape}")
        R, o = self.ground_from_world, self.origin_world
        d = [p[..., k] - o[k] for k in range(3)]
        out = np.empty(p.shape, dtype=np.float64)
        for i in range(3):
            row = d[0] * R[i, 0]
            row += d[1] * R[i, 1]
            row += d[2] * R[i, 2]
            out[..., i] = row
        return out

    def to_world(self, points_ground: np.ndarray) -> np.ndarray:
        """(..., 3) ground (u, v, w) -> (..., 3) world points."""
        g = np.asarray(points_ground, dtype=np.float64)
        if g.shape[-1] != 3:
            raise ValueError(f"to_world: points must have shape (..., 3), got {g.shape}")
        return g @ self.ground_from_world + self.origin_world

    def to_dict(self) -> dict:
        """JSON-friendly form (floats round-trip exactly)."""
        return {"ground_from_world": self.ground_from_world.tolist(),
                "origin_world": self.origin_world.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> "GroundFrame":
        """Inverse of ``to_dict``."""
        return cls(np.array(data["ground_from_world"]), np.array(data["origin_world"]))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x)


def _centres_and_axes(cam_from_world: np.ndarray):
    """Camera centres (V, 3), viewing directions (V, 3) and image-up directions (V, 3), world."""
    T = np.asarray(cam_from_world, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"ground frame: cam_from_world must be (V, 4, 4) with V >= 1, got {T.shape}")
    R, t = T[:, :3, :3], T[:, :3, 3]
    centres = -np.einsum("vji,vj->vi", R, t)
    return centres, R[:, 2, :], -R[:, 1, :]


def estimate_up(cam_from_world: np.ndarray, method: UpMethod = "auto",
                collinear_ratio: float = 0.05, planar_ratio: float = 0.5) -> np.ndarray:
    """(3,) unit world up direction from (V, 4, 4) cameras.

    Methods:
        view_direction: minus the mean viewing direction (nadir and oblique surveys).
        image_up: the mean image-up direction (upright photos, object orbits).
        auto (aerial surveys): the normal of a plane fitted to the camera centres when they
            spread in two directions (singular values s1 >= s2 >= s3 of the centred centres with
            s2 / s1 >= ``collinear_ratio`` and s3 / s2 <= ``planar_ratio``); for near-collinear
            centres (a single strip) minus the mean viewing direction with its along-strip part
            removed (this cancels a forward or backward camera tilt); otherwise (one camera,
            centres spread in 3D) ``view_direction``. The plane normal is oriented towards the
            side the cameras look away from (cameras above the ground), falling back to image-up
            when the cameras look horizontally on average.
    """
    centres, view_dirs, image_ups = _centres_and_axes(cam_from_world)
    anti_view = -view_dirs.mean(axis=0)
    mean_up = image_ups.mean(axis=0)

    def reference(vectors_removed: np.ndarray | None = None) -> np.ndarray:
        for candidate in (anti_view, mean_up):
            if vectors_removed is not None:
                candidate = candidate - (candidate @ vectors_removed) * vectors_removed
            if np.linalg.norm(candidate) >= _MIN_MEAN_LENGTH:
                return _unit(candidate)
        raise ValueError("ground frame: the cameras agree on neither a viewing direction nor an "
                         "image-up direction; pass an explicit up axis")

    if method == "view_direction":
        if np.linalg.norm(anti_view) < _MIN_MEAN_LENGTH:
            raise ValueError("ground frame: cameras look in opposing directions; "
                             "method='view_direction' needs a common viewing direction")
        return _unit(anti_view)
    if method == "image_up":
        if np.linalg.norm(mean_up) < _MIN_MEAN_LENGTH:
            raise ValueError("ground frame: image-up directions cancel out; "
                             "method='image_up' needs upright images")
        return _unit(mean_up)
    if method != "auto":
        raise ValueError(f"ground frame: unknown method {method!r}; "
                         f"expected 'auto', 'view_direction' or 'image_up'")

    centred = centres - centres.mean(axis=0)
    # thin SVD: the full one also builds U, (V, V): 800 MB at 10,000 views
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    s = np.concatenate([s, np.zeros(3 - len(s))])
    scale = max(s[0], 1e-300)
    spread_2d = s[0] > 0 and s[1] / scale >= collinear_ratio
    if len(centres) >= 3 and spread_2d and s[2] <= planar_ratio * s[1]:
        normal = vt[2]
        ref = reference()
        return normal if normal @ ref >= 0 else -normal
    if len(centres) >= 2 and s[0] > 0 and s[1] / scale < collinear_ratio:
        return reference(vectors_removed=vt[0])
    return reference()


def _horizontal_axis(centres: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3,) unit horizontal direction: the main direction of the centres' horizontal spread."""
    flat = centres - centres.mean(axis=0)
    flat = flat - np.outer(flat @ up, up)
    _, s, vt = np.linalg.svd(flat, full_matrices=False)
    if s[0] > 1e-9 * max(1.0, np.abs(centres).max()):
        u = vt[0] - (vt[0] @ up) * up
    else:  # no horizontal spread: the world axis least aligned with up
        axis = np.eye(3)[np.argmin(np.abs(up))]
        u = axis - (axis @ up) * up
    u = _unit(u)
    return u if u[np.argmax(np.abs(u))] > 0 else -u  # a deterministic sign


def ground_frame_from_cameras(cam_from_world: np.ndarray, method: UpMethod = "auto",
                              up_world: np.ndarray | None = None) -> GroundFrame:
    """Ground frame of a camera set: (V, 4, 4) cam_from_world -> GroundFrame.

    w = ``up_world`` when given, else ``estimate_up(cam_from_world, method)``; u = the main
    horizontal direction of the camera centres (tiles align with the flight lines), with a
    deterministic sign; v = w x u; origin = centroid of the camera centres.
    """
    centres, _, _ = _centres_and_axes(cam_from_world)
    up = estimate_up(cam_from_world, method) if up_world is None else _unit(np.asarray(up_world, float))
    u = _horizontal_axis(centres, up)
    v = np.cross(up, u)
    return GroundFrame(np.stack([u, v, up]), centres.mean(axis=0))


def ground_bounds(frame: GroundFrame, points_world: np.ndarray) -> np.ndarray:
    """(4,) ground AABB (u_min, v_min, u_max, v_max) of (N, 3) world points; NaN when none is finite."""
    uv = frame.to_ground(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))[:, :2]
    uv = uv[np.isfinite(uv).all(axis=1)]
    if len(uv) == 0:
        return np.full(4, np.nan)
    return np.concatenate([uv.min(axis=0), uv.max(axis=0)])
