"""Ray-cast rendering of a ``World``: exact depth, textured Lambertian colour, sensor effects.

Convention:
    Pixel (x, y) with integer centres looks along ``K^-1 (x, y, 1)`` rotated into the world,
    a direction whose camera z is 1, so open3d's hit distance ``t_hit`` *is* the depth (camera
    z) in metres. Depth is 0 where a ray hits nothing. Colour is anti-aliased with
    ``supersample x supersample`` rays per pixel at offsets ``(k + 0.5) / s - 0.5``; depth and
    labels come from the single centre ray. Albedo is a deterministic function of the hit
    point (and the hit triangle), so every view sees the same surface pattern; light is
    ambient + sun (Lambert, with cast shadows); the sensor applies the view's gain and white
    balance in linear light, gamma 1/2.2, then Gaussian noise in 8-bit levels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.synth import materials as mat
from pipeline.synth.flight import Camera
from pipeline.synth.world import OBJECT_GEOMETRY, TERRAIN_GEOMETRY, World

GAMMA = 2.2
SKY_LINEAR = mat.srgb_to_linear((160, 190, 225))
MARKING_LINEAR = mat.srgb_to_linear((235, 235, 230))
SHADOW_OFFSET_M = 0.05
# Texture footprints grow with obliquity up to this factor.
MAX_FOOTPRINT_STRETCH = 3.0


@dataclass(frozen=True, eq=False)
class RenderedView:
    """One view: ``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32 metres (0 = no
    surface), ``labels`` (H, W) uint8 (``materials.LABELS``), ``clean_rgb`` (H, W, 3) float32 in
    [0, 1]: the image before the view's gain, white balance and noise."""

    image: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    clean_rgb: np.ndarray


@dataclass(frozen=True, eq=False)
class RenderedViews:
    """V views: ``images`` (V, H, W, 3) uint8, ``depths`` (V, H, W) float32 metres,
    ``labels`` (V, H, W) uint8."""

    images: np.ndarray
    depths: np.ndarray
    labels: np.ndarray


def _cast(world: World, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], axis=1).astype(np.float32)
    hits = world.raycasting.cast_rays(o3d.core.Tensor(rays))
    return {k: hits[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids",
                                         "primitive_normals")}


def _blend(out: np.ndarray, share: np.ndarray, texture, u: np.ndarray, v: np.ndarray,
           fp: np.ndarray) -> None:
    """In place: ``out += share * (texture(u, v) - out)`` where ``share`` (N,) is positive."""
    sel = np.flatnonzero(share > 0)
    if sel.size:
        out[sel] += share[sel, None] * (texture.sample(u[sel], v[sel], fp[sel]) - out[sel])


def _ground_albedo(world: World, xy: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """(N, 3) albedo of terrain points (N, 2): grass, soil and crop fields blended by the
    ground map, then asphalt and white markings painted where the roads are."""
    tex = world.materials.textures
    x, y = xy[:, 0], xy[:, 1]
    soil, crop, bright = world.ground_map.sample(x, y).T
    out = tex[mat.GRASS].sample(x, y, fp)
    _blend(out, soil, tex[mat.SOIL], x, y, fp)
    c, s = np.cos(world.roads.grid_angle_rad), np.sin(world.roads.grid_angle_rad)
    _blend(out, crop, tex[mat.CROP], c * x + s * y, c * y - s * x, fp)  # rows follow the roads
    out *= bright[:, None]
    road, marking = world.roads.paint(xy, fp)
    _blend(out, road, tex[mat.ASPHALT], x, y, fp)
    sel = np.flatnonzero(marking > 0)
    out[sel] += marking[sel, None] * (MARKING_LINEAR - out[sel])
    return out


def _object_albedo(world: World, prim: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   fp: np.ndarray) -> np.ndarray:
    """(N, 3) albedo of object hits: triangle ids (N,), points (N, 3), raw normals (N, 3).

    Surface coordinates: near-horizontal faces use the object's own rotated x, y; steep faces
    (walls) use (along the face, height above the object's ground); roof slopes use (along the
    eave, across it in plan). All offset per object.
    """
    obj = world.tri_object[prim]
    table = world.objects
    rel = points[:, :2] - table.center_xy[obj]
    horiz = np.hypot(normals[:, 0], normals[:, 1])
    flat = horiz < 0.3
    safe = np.where(flat, 1.0, horiz)
    h = normals[:, :2] / safe[:, None]
    u = -h[:, 1] * rel[:, 0] + h[:, 0] * rel[:, 1]
    v = np.where(np.abs(normals[:, 2]) < 0.5, points[:, 2] - table.ground_z[obj],
                 h[:, 0] * rel[:, 0] + h[:, 1] * rel[:, 1])
    ca, sa = np.cos(table.angle[obj]), np.sin(table.angle[obj])
    u = np.where(flat, ca * rel[:, 0] + sa * rel[:, 1], u) + table.uv_offset[obj, 0]
    v = np.where(flat, -sa * rel[:, 0] + ca * rel[:, 1], v) + table.uv_offset[obj, 1]
    tex_ids = world.tri_texture[prim]
    out = np.empty((len(prim), 3), np.float32)
    for tex_id in np.unique(tex_ids):
        sel = np.flatnonzero(tex_ids == tex_id)
        out[sel] = world.materials.textures[tex_id].sample(u[sel], v[sel], fp[sel])
    return out * table.tint[obj]


def _radiance(world: World, origin: np.ndarray, dirs: np.ndarray, hits: dict, focal_px: float,
              supersample: int, shadows: bool) -> np.ndarray:
    """(N, 3) float32 linear radiance (before the view's gain) along rays ``dirs`` (N, 3)."""
    t = hits["t_hit"]
    out = np.empty(dirs.shape, np.float32)
    out[:] = SKY_LINEAR
    hit = np.flatnonzero(np.isfinite(t))
    if hit.size == 0:
        return out
    d = dirs[hit].astype(np.float32)
    th = t[hit]
    points = origin.astype(np.float32) + th[:, None] * d
    n_raw = hits["primitive_normals"][hit]
    dnorm = np.sqrt(np.einsum("ij,ij->i", d, d))
    cos_view = np.einsum("ij,ij->i", n_raw, d) / dnorm
    n = n_raw * np.where(cos_view > 0, np.float32(-1), np.float32(1))[:, None]
    stretch = np.minimum(1.0 / np.maximum(np.abs(cos_view), 1e-3), MAX_FOOTPRINT_STRETCH)
    fp = th * dnorm * stretch / np.float32(focal_px * supersample)

    albedo = np.empty((hit.size, 3), np.float32)
    geom = hits["geometry_ids"][hit]
    g = np.flatnonzero(geom == TERRAIN_GEOMETRY)
    albedo[g] = _ground_albedo(world, points[g, :2], fp[g])
    o = np.flatnonzero(geom == OBJECT_GEOMETRY)
    if o.size:
        prim = hits["primitive_ids"][hit[o]].astype(np.int64)
        albedo[o] = _object_albedo(world, prim, points[o], n_raw[o], fp[o])

    lambert = np.maximum(n @ world.sun_dir.astype(np.float32), 0.0)
    if shadows:
        idx = np.flatnonzero(lambert > 0)
        if idx.size:
            rays = np.empty((idx.size, 6), np.float32)
            rays[:, :3] = points[idx] + np.float32(SHADOW_OFFSET_M) * n[idx]
            rays[:, 3:] = world.sun_dir
            # Beyond this distance a sun ray is above everything (sun_dir has unit length).
            tfar = (world.top_z - float(rays[:, 2].min()) + 1.0) / world.sun_dir[2]
            blocked = world.raycasting.test_occlusions(o3d.core.Tensor(rays), tfar=tfar).numpy()
            lambert[idx[blocked]] = 0.0
    irradiance = (world.ambient + (1.0 - world.ambient) * lambert) * world.exposure
    out[hit] = albedo * irradiance[:, None]
    return out


def _centre_labels(world: World, points: np.ndarray, hits: dict, hit: np.ndarray) -> np.ndarray:
    labels = np.zeros(len(hits["t_hit"]), np.uint8)
    geom = hits["geometry_ids"][hit]
    g = geom == TERRAIN_GEOMETRY
    _, beyond, _, _ = world.roads.nearest(points[g, :2])
    labels[hit[g]] = np.where(beyond < 0, mat.LABEL["road"], mat.LABEL["ground"])
    o = geom == OBJECT_GEOMETRY
    labels[hit[o]] = world.tri_label[hits["primitive_ids"][hit[o]].astype(np.int64)]
    return labels


def render_view(world: World, camera: Camera, supersample: int = 2,
                shadows: bool = True) -> RenderedView:
    """Render one view (see the module's convention)."""
    W, H, s = camera.width, camera.height, supersample
    origin = camera.center_world
    ys, xs = np.mgrid[0:H, 0:W]
    centre_dirs = camera.pixel_rays_world(xs.ravel(), ys.ravel())
    centre = _cast(world, origin, centre_dirs)
    t = centre["t_hit"]
    hit = np.flatnonzero(np.isfinite(t))
    depth = np.zeros(H * W, np.float32)
    depth[hit] = t[hit]
    points = origin + depth[:, None].astype(np.float64) * centre_dirs
    labels = _centre_labels(world, points, centre, hit)

    f = float(camera.K[0, 0])
    if s == 1:
        radiance = _radiance(world, origin, centre_dirs, centre, f, 1, shadows)
    else:
        offsets = (np.arange(s) + 0.5) / s - 0.5
        sub_y = (np.arange(H)[:, None] + offsets[None]).ravel()
        sub_x = (np.arange(W)[:, None] + offsets[None]).ravel()
        gy, gx = np.meshgrid(sub_y, sub_x, indexing="ij")
        dirs = camera.pixel_rays_world(gx.ravel(), gy.ravel())
        radiance = _radiance(world, origin, dirs, _cast(world, origin, dirs), f, s, shadows)
        radiance = cv2.resize(radiance.reshape(H * s, W * s, 3), (W, H),
                              interpolation=cv2.INTER_AREA)
    radiance = radiance.reshape(H, W, 3)

    clean = np.clip(radiance, 0.0, 1.0) ** (1.0 / GAMMA)
    sensor = radiance * (camera.gain * np.asarray(camera.white_balance, np.float32))
    display = np.clip(sensor, 0.0, 1.0) ** (1.0 / GAMMA) * 255.0
    noise = np.random.default_rng(camera.noise_seed).normal(0.0, world.noise_std_dn, display.shape)
    image = np.clip(np.rint(display + noise), 0, 255).astype(np.uint8)
    return RenderedView(image, depth.reshape(H, W), labels.reshape(H, W),
                        clean.astype(np.float32))


def render_views(world: World, cameras: list[Camera], supersample: int = 2,
                 shadows: bool = True) -> RenderedViews:
    """Render ``cameras`` (all of one size) in memory, e.g. for on-the-fly training samples."""
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"render_views needs cameras of one size, got {sorted(sizes)}")
    views = [render_view(world, cam, supersample, shadows) for cam in cameras]
    return RenderedViews(np.stack([v.image for v in views]), np.stack([v.depth for v in views]),
                         np.stack([v.labels for v in views]))
