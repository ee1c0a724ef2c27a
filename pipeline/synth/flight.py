"""Camera layout of a drone survey: a nadir lawn-mower grid plus oblique views.

Convention:
    World frame: metres, z up, the terrain's mean level at z = 0. ``Camera.cam_from_world`` is
    (4, 4) with OpenCV axes (x right, y down, z forward); ``K`` has integer pixel centres, so
    pixel (x, y) is the ray ``K^-1 (x, y, 1)`` and the image centre is ((W - 1) / 2, (H - 1) / 2).
    Nadir images have their x axis across the flight line (the long side covers the line
    spacing) and their top towards the direction of flight; flight lines alternate direction.
    Oblique views look down by their tilt from nadir, their top away from the camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.synth.config import SceneParams

OBLIQUE_TILT_SPREAD_DEG = 2.5


@dataclass(frozen=True, eq=False)
class Camera:
    """One view: pinhole intrinsics, pose, and its capture settings.

    ``gain`` multiplies the exposure, ``white_balance`` (3,) the RGB channels, and
    ``noise_seed`` seeds the view's sensor noise.
    """

    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    gain: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise_seed: int = 0
    kind: Literal["nadir", "oblique"] = "nadir"

    @property
    def world_from_cam(self) -> np.ndarray:
        """(4, 4) inverse pose."""
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = R.T, -R.T @ t
        return out

    @property
    def center_world(self) -> np.ndarray:
        """(3,) camera centre."""
        return self.world_from_cam[:3, 3]

    def pixel_rays_world(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N, 3) world directions of pixels (x, y) (N,), scaled so their camera z is 1:
        the point at depth d is ``center + d * ray``."""
        k_inv = np.linalg.inv(self.K)
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        cam = [k_inv[r, 0] * x + k_inv[r, 1] * y + k_inv[r, 2] for r in range(3)]
        R = self.cam_from_world[:3, :3]  # world direction = R^T @ cam direction
        out = np.empty((x.size, 3))
        for c in range(3):
            out[:, c] = R[0, c] * cam[0] + R[1, c] * cam[1] + R[2, c] * cam[2]
        return out


def focal_px(width: int, horizontal_fov_deg: float) -> float:
    """Focal length in pixels giving ``horizontal_fov_deg`` across ``width`` pixels."""
    return 0.5 * width / np.tan(np.radians(0.5 * horizontal_fov_deg))


def _rotation_about(axis_angle: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(axis_angle)
    if angle == 0:
        return np.eye(3)
    k = axis_angle / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def look_pose(center: np.ndarray, tilt_rad: float, azimuth_rad: float,
              jitter: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``center`` looking down, tilted by ``tilt_rad`` from
    nadir towards ``azimuth_rad`` (counter-clockwise from world x), image top towards the
    azimuth; ``jitter`` (3,) is an extra rotation vector in camera axes (radians)."""
    heading = np.array([np.cos(azimuth_rad), np.sin(azimuth_rad), 0.0])
    forward = np.sin(tilt_rad) * heading + np.array([0.0, 0.0, -np.cos(tilt_rad)])
    top = heading - (heading @ forward) * forward
    down = -top / np.linalg.norm(top)
    right = np.cross(down, forward)
    world_from_cam = np.stack([right, down, forward], axis=1)
    if jitter is not None:
        world_from_cam = world_from_cam @ _rotation_about(jitter)
    out = np.eye(4)
    out[:3, :3] = world_from_cam.T
    out[:3, 3] = -world_from_cam.T @ center
    return out


def plan_flight(params: SceneParams, num_views: int, size: tuple[int, int],
                rng: np.random.Generator) -> list[Camera]:
    """``num_views`` cameras: nadir lawn-mower lines first, then obliques aimed inside the
    nadir block, all at ``params.altitude_m`` above z = 0 (with jitter)."""
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    width, height = size
    f = focal_px(width, params.horizontal_fov_deg)
    jitter_pp = params.principal_point_jitter
    K = np.array([[f, 0.0, 0.5 * (width - 1) + rng.uniform(-1, 1) * jitter_pp * width],
                  [0.0, f, 0.5 * (height - 1) + rng.uniform(-1, 1) * jitter_pp * height],
                  [0.0, 0.0, 1.0]])
    num_oblique = int(round(num_views * params.oblique_share)) if num_views > 1 else 0
    num_nadir = num_views - num_oblique
    alt = params.altitude_m
    line_step = alt * width / f * (1.0 - params.side_overlap)
    shot_step = alt * height / f * (1.0 - params.forward_overlap)
    lines = max(1, int(round(np.sqrt(num_nadir * shot_step / line_step))))
    shots = -(-num_nadir // lines)
    heading = np.radians(params.flight_heading_deg)
    along = np.array([np.cos(heading), np.sin(heading)])
    across = np.array([-along[1], along[0]])
    att = np.radians(params.attitude_jitter_deg)

    centers, tilts, azimuths = [], [], []
    line = np.arange(num_nadir) // shots
    shot = np.arange(num_nadir) % shots
    shot = np.where(line % 2 == 1, shots - 1 - shot, shot)  # serpentine
    a = (shot - 0.5 * (shots - 1)) * shot_step
    c = (line - 0.5 * (lines - 1)) * line_step
    xy = a[:, None] * along + c[:, None] * across
    centers += list(xy)
    tilts += [0.0] * num_nadir
    azimuths += list(heading + np.pi * (line % 2))

    half_a, half_c = 0.5 * shots * shot_step, 0.5 * lines * line_step
    for _ in range(num_oblique):
        tilt = np.radians(params.oblique_tilt_deg + rng.uniform(-1, 1) * OBLIQUE_TILT_SPREAD_DEG)
        azimuth = rng.uniform(0, 2 * np.pi)
        target = rng.uniform(-half_a, half_a) * along + rng.uniform(-half_c, half_c) * across
        look = np.array([np.cos(azimuth), np.sin(azimuth)])
        centers.append(target - look * alt * np.tan(tilt))
        tilts.append(tilt)
        azimuths.append(azimuth)

    cameras = []
    for i, (xy_i, tilt, azimuth) in enumerate(zip(centers, tilts, azimuths)):
        center = np.array([*(xy_i + rng.normal(0, params.position_jitter_m, 2)),
                           alt * (1.0 + rng.normal(0, params.altitude_jitter))])
        pose = look_pose(center, tilt, azimuth, rng.normal(0, att, 3))
        gain = float(np.exp(rng.normal(0, params.exposure_jitter)))
        wb = tuple(float(v) for v in np.exp(rng.normal(0, params.white_balance_jitter, 3)))
        cameras.append(Camera(K.copy(), pose, width, height, gain, wb,
                              int(rng.integers(2 ** 31)), "nadir" if i < num_nadir else "oblique"))
    return cameras


def ground_bounds(cameras: list[Camera], ground_z: float, max_range_m: float) -> np.ndarray:
    """(4,) x_min, y_min, x_max, y_max of where the cameras' image borders meet the plane
    ``z = ground_z`` (rays that would go further than ``max_range_m`` horizontally are cut)."""
    points = []
    for cam in cameras:
        t = np.linspace(0.0, 1.0, 5)
        w, h = cam.width - 1, cam.height - 1
        x = np.r_[t * w, t * w, np.zeros(5), np.full(5, w)]
        y = np.r_[np.zeros(5), np.full(5, h), t * h, t * h]
        rays = cam.pixel_rays_world(x, y)
        center = cam.center_world
        down = np.minimum(rays[:, 2], -1e-6)
        dist = (ground_z - center[2]) / down
        horizontal = np.linalg.norm(rays[:, :2], axis=1) * dist
        dist = np.where(horizontal > max_range_m, dist * max_range_m / horizontal, dist)
        points.append(center[:2] + rays[:, :2] * dist[:, None])
    points = np.concatenate(points)
    return np.r_[points.min(axis=0), points.max(axis=0)]
