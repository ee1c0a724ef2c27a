"""Test helper: an exact analytic aerial scene, the ground plane z = 0 plus three boxes.

Depth maps come from ray casting in numpy (ray-plane and ray-box slab intersection), so every
expectation in the fusion tests is independent of the code under test. World z is up; cameras
(OpenCV axes) hover about 20 m up looking down, f = 100 px at 96 x 72, so the ground sample
distance is about 0.2 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WIDTH, HEIGHT, FOCAL_PX = 96, 72, 100.0
GSD_M = 20.0 / FOCAL_PX
BOXES = (  # (min corner, max corner), metres
    ((-4.0, -3.0, 0.0), (-1.5, -1.0, 2.0)),
    ((1.0, 0.5, 0.0), (3.0, 2.5, 3.0)),
    ((-1.0, 2.5, 0.0), (1.0, 4.0, 1.2)),
)
CAMERAS = (  # (centre, look-at target)
    ((0.0, 0.0, 20.0), (0.0, 0.0, 0.0)),
    ((5.0, 0.0, 20.0), (1.0, 0.0, 0.0)),
    ((-5.0, 1.0, 20.0), (-1.0, 0.5, 0.0)),
    ((0.0, 5.0, 19.0), (0.0, 1.0, 0.0)),
    ((1.0, -5.0, 21.0), (0.5, -1.0, 0.0)),
)


def look_at(center, target) -> np.ndarray:
    """(4, 4) cam_from_world of a camera at ``center`` looking at ``target`` (image down ~ -y)."""
    center, target = np.asarray(center, float), np.asarray(target, float)
    forward = (target - center) / np.linalg.norm(target - center)
    right = np.cross(np.array([0.0, -1.0, 0.0]), forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    out = np.eye(4)
    out[:3, :3] = np.stack([right, down, forward])
    out[:3, 3] = -out[:3, :3] @ center
    return out


def intrinsics() -> np.ndarray:
    return np.array([[FOCAL_PX, 0, (WIDTH - 1) / 2], [0, FOCAL_PX, (HEIGHT - 1) / 2], [0, 0, 1.0]])


def ray_cast(K: np.ndarray, cam_from_world: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Depth (camera z), world unit normal and face id (0 ground, 1 + 6 box + 2 axis + side) of
    the first surface hit at pixels (xs, ys)."""
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    origin = -R.T @ t
    rays_cam = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    dirs = (R.T @ rays_cam).T                                   # (P, 3), camera z component 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
        normal = np.tile([0.0, 0.0, 1.0], (len(dirs), 1))
        face_id = np.zeros(len(dirs), dtype=int)
        for box, (lo, hi) in enumerate(BOXES):
            lo, hi = np.asarray(lo), np.asarray(hi)
            t1, t2 = (lo - origin) / dirs, (hi - origin) / dirs
            t_near = np.minimum(t1, t2).max(axis=1)
            t_far = np.maximum(t1, t2).min(axis=1)
            hit = (t_near <= t_far) & (t_near > 0) & (t_near < t_best)
            axis = np.minimum(t1, t2).argmax(axis=1)
            face = np.zeros_like(dirs)
            face[np.arange(len(dirs)), axis] = -np.sign(dirs[np.arange(len(dirs)), axis])
            side = (dirs[np.arange(len(dirs)), axis] < 0).astype(int)
            t_best = np.where(hit, t_near, t_best)
            normal = np.where(hit[:, None], face, normal)
            face_id = np.where(hit, 1 + 6 * box + 2 * axis + side, face_id)
    return t_best.reshape(xs.shape), normal.reshape(*xs.shape, 3), face_id.reshape(xs.shape)


def surface_distance(points: np.ndarray) -> np.ndarray:
    """(P,) exact distance of world points to the scene's surfaces (plane and box boundaries)."""
    dist = np.abs(points[:, 2])
    for lo, hi in BOXES:
        centre, half = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
        q = np.abs(points - centre) - half
        box = np.linalg.norm(np.maximum(q, 0), axis=1) + np.abs(np.minimum(q.max(axis=1), 0))
        dist = np.minimum(dist, box)
    return dist


def project(K, cam_from_world, world: np.ndarray):
    """Pixel (P, 2) and depth (P,) of world points (P, 3)."""
    cam = world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    pix = cam @ K.T
    return pix[:, :2] / pix[:, 2:], cam[:, 2]


@dataclass(frozen=True)
class AnalyticScene:
    K: np.ndarray                 # (V, 3, 3)
    cam_from_world: np.ndarray    # (V, 4, 4)
    depth: np.ndarray             # (V, H, W) float64, exact
    normal_world: np.ndarray      # (V, H, W, 3) exact surface normals
    face_id: np.ndarray           # (V, H, W) which face each pixel sees
    colors: np.ndarray            # (V, H, W, 3) uint8 checkerboard of the world xy

    def world_points(self, view: int) -> np.ndarray:
        """(H * W, 3) exact world points of a view's pixels, row-major."""
        ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
        rays = np.linalg.inv(self.K[view]) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        cam = rays * self.depth[view].ravel()
        R, t = self.cam_from_world[view, :3, :3], self.cam_from_world[view, :3, 3]
        return (R.T @ (cam - t[:, None])).T

    def num_framing_views(self, view: int, sources) -> np.ndarray:
        """(H, W) how many ``sources`` hold each pixel's surface point within their pixel
        centres, in front of the camera, visible or not."""
        world = self.world_points(view)
        count = np.zeros(len(world), dtype=int)
        for j in sources:
            pix, z = project(self.K[j], self.cam_from_world[j], world)
            count += ((pix[:, 0] >= 0) & (pix[:, 0] <= WIDTH - 1) & (pix[:, 1] >= 0)
                      & (pix[:, 1] <= HEIGHT - 1) & (z > 0))
        return count.reshape(HEIGHT, WIDTH)

    def num_seeing_views(self, view: int, sources) -> np.ndarray:
        """(H, W) how many ``sources`` see each pixel's surface point: unoccluded, inside the
        image, and sampled by that view's depth map (its nearest pixel shows the same face, so
        faces foreshortened to less than a pixel there do not count)."""
        world = self.world_points(view)
        own_face = self.face_id[view].ravel()
        count = np.zeros(len(world), dtype=int)
        for j in sources:
            pix, z = project(self.K[j], self.cam_from_world[j], world)
            inside = ((pix[:, 0] >= 0) & (pix[:, 0] <= WIDTH - 1) & (pix[:, 1] >= 0)
                      & (pix[:, 1] <= HEIGHT - 1) & (z > 0))
            cast, _, _ = ray_cast(self.K[j], self.cam_from_world[j], pix[:, 0], pix[:, 1])
            nearest = np.clip(np.rint(pix), 0, [WIDTH - 1, HEIGHT - 1]).astype(int)
            nearest_face = self.face_id[j][nearest[:, 1], nearest[:, 0]]
            count += inside & (np.abs(cast - z) <= 1e-6 * z) & (nearest_face == own_face)
        return count.reshape(HEIGHT, WIDTH)


def build_scene() -> AnalyticScene:
    K = intrinsics()
    Ts, depths, normals, faces = [], [], [], []
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    for centre, target in CAMERAS:
        T = look_at(centre, target)
        depth, normal, face = ray_cast(K, T, xs, ys)
        Ts.append(T)
        depths.append(depth)
        normals.append(normal)
        faces.append(face)
    scene = AnalyticScene(np.stack([K] * len(CAMERAS)), np.stack(Ts), np.stack(depths),
                          np.stack(normals), np.stack(faces),
                          np.zeros((len(CAMERAS), HEIGHT, WIDTH, 3), np.uint8))
    for v in range(len(CAMERAS)):
        world = scene.world_points(v)
        cell = (np.floor(world[:, 0] / 0.5) + np.floor(world[:, 1] / 0.5)).astype(int) % 2
        scene.colors[v] = np.where(cell[:, None] == 1, [200, 60, 30], [30, 90, 220]).reshape(
            HEIGHT, WIDTH, 3).astype(np.uint8)
    return scene
