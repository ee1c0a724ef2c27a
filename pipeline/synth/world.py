"""The procedural world: terrain heightfield, roads, buildings, trees, materials and light.

Convention:
    World frame: metres, z up, x/y horizontal, centred on the survey so that float32 ray
    casting stays precise; the terrain's mean height is 0. The ray-casting scene holds the
    terrain as geometry 0 and all objects (buildings, rooftop units, trees) as geometry 1; for
    geometry 1, per-triangle arrays (``tri_texture``, ``tri_label``, ``tri_object``) describe
    each triangle and ``objects`` each object. ``sun_dir`` points from the ground towards the sun.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import open3d as o3d

from pipeline.synth.config import SceneParams, SynthConfig
from pipeline.synth.flight import Camera, ground_bounds
from pipeline.synth.layout import Trees, place_buildings, place_trees
from pipeline.synth.materials import (CROWN_BROADLEAF, CROWN_CONIFER, TRUNK, MaterialLibrary,
                                      build_materials)
from pipeline.synth.meshes import (Buildings, MeshBuilder, add_buildings, add_cones,
                                   add_ellipsoids, add_trunks)
from pipeline.synth.roads import RoadNetwork, make_roads
from pipeline.synth.textures import MacroMap, fractal_noise

TERRAIN_GEOMETRY, OBJECT_GEOMETRY = 0, 1
# Terrain and layout grids use cells of at least this size, and at most this many per side.
MIN_TERRAIN_CELL_M, MAX_TERRAIN_CELLS = 1.0, 800
MIN_MACRO_CELL_M, MAX_MACRO_CELLS = 1.0, 1024
MIN_TEXEL_M = 0.004
# Terrain peaks stay below this share of the flying height (buildings: see layout).
MAX_TERRAIN_SHARE = 0.25


@dataclass(frozen=True, eq=False)
class Terrain:
    """Heightfield ``heights`` (rows, cols): sample (i, j) at ``origin_xy + (j, i) * cell_m``."""

    heights: np.ndarray
    origin_xy: tuple[float, float]
    cell_m: float

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bilinear terrain height at world points (N, 2) (edges extend outwards)."""
        rows, cols = self.heights.shape
        g = (np.asarray(xy, np.float64) - self.origin_xy) / self.cell_m
        gx, gy = np.clip(g[:, 0], 0, cols - 1), np.clip(g[:, 1], 0, rows - 1)
        j0, i0 = np.minimum(gx.astype(int), cols - 2), np.minimum(gy.astype(int), rows - 2)
        fx, fy = gx - j0, gy - i0
        h = self.heights
        top = h[i0, j0] * (1 - fx) + h[i0, j0 + 1] * fx
        bottom = h[i0 + 1, j0] * (1 - fx) + h[i0 + 1, j0 + 1] * fx
        return top * (1 - fy) + bottom * fy

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (rows * cols, 3), triangles (2 (rows-1)(cols-1), 3)) facing up."""
        rows, cols = self.heights.shape
        jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
        x = self.origin_xy[0] + jj * self.cell_m
        y = self.origin_xy[1] + ii * self.cell_m
        verts = np.stack([x, y, self.heights], -1).reshape(-1, 3)
        idx = np.arange(rows * cols).reshape(rows, cols)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        tris = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                               np.stack([a, d, c], -1).reshape(-1, 3)])
        return verts, tris


@dataclass(frozen=True, eq=False)
class ObjectTable:
    """Per object (O,): ``center_xy`` (O, 2), ``angle`` (O,) rad, ``ground_z`` (O,) where wall
    patterns start, ``uv_offset`` (O, 2) metres, ``tint`` (O, 3) albedo multipliers."""

    center_xy: np.ndarray
    angle: np.ndarray
    ground_z: np.ndarray
    uv_offset: np.ndarray
    tint: np.ndarray


@dataclass(frozen=True, eq=False)
class World:
    """Everything ``render`` needs to draw any view of one scene."""

    terrain: Terrain
    roads: RoadNetwork
    ground_map: MacroMap
    """Channels: soil share, crop share, brightness (all on the ground)."""
    materials: MaterialLibrary
    object_vertices: np.ndarray
    object_triangles: np.ndarray
    tri_texture: np.ndarray
    tri_label: np.ndarray
    tri_object: np.ndarray
    objects: ObjectTable
    sun_dir: np.ndarray
    ambient: float
    exposure: float
    """Linear gain mapping shaded albedo to the sensor's range before per-view gain."""
    noise_std_dn: float
    bounds_xy: np.ndarray
    """(4,) x_min, y_min, x_max, y_max of the modelled area."""
    num_buildings: int
    num_trees: int
    top_z: float
    """Height of the highest vertex (shadow rays stop above it)."""

    def __getstate__(self) -> dict:
        """Pickle without the open3d scene (rebuilt on first use)."""
        state = self.__dict__.copy()
        state.pop("raycasting", None)
        return state

    @cached_property
    def raycasting(self) -> o3d.t.geometry.RaycastingScene:
        """The open3d scene (built on first use): terrain = geometry 0, objects = geometry 1."""
        scene = o3d.t.geometry.RaycastingScene()
        verts, tris = self.terrain.mesh()
        scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                            o3d.core.Tensor(tris.astype(np.uint32)))
        if len(self.object_triangles):
            scene.add_triangles(o3d.core.Tensor(self.object_vertices.astype(np.float32)),
                                o3d.core.Tensor(self.object_triangles.astype(np.uint32)))
        return scene


def _smooth_mask(field: np.ndarray, share: float, softness: float = 0.3) -> np.ndarray:
    """1 on about ``share`` of ``field``'s area (its highest values), 0 elsewhere, soft edges."""
    if share <= 0:
        return np.zeros_like(field)
    if share >= 1:
        return np.ones_like(field)
    threshold = np.quantile(field, 1.0 - share)
    return np.clip(0.5 + (field - threshold) / softness, 0.0, 1.0)


def _grid(bounds: np.ndarray, min_cell: float, max_cells: int) -> tuple[float, int, int]:
    extent = bounds[2:] - bounds[:2]
    cell = max(min_cell, float(extent.max()) / max_cells)
    cols, rows = (np.ceil(extent / cell).astype(int) + 1)
    return cell, int(rows), int(cols)


def _make_terrain(params: SceneParams, bounds: np.ndarray, rng: np.random.Generator) -> Terrain:
    """Smooth fractal relief with peaks below ``MAX_TERRAIN_SHARE`` of the flying height."""
    cell, rows, cols = _grid(bounds, MIN_TERRAIN_CELL_M, MAX_TERRAIN_CELLS)
    wl = params.terrain_wavelength_m
    heights = params.terrain_relief_m * fractal_noise(rng, (rows, cols), cell, wl, 20 * wl,
                                                      slope=1.5).astype(np.float64)
    heights *= min(1.0, MAX_TERRAIN_SHARE * params.altitude_m / max(float(heights.max()), 1e-9))
    return Terrain(heights, (float(bounds[0]), float(bounds[1])), cell)


def _make_maps(params: SceneParams, bounds: np.ndarray, rng: np.random.Generator
               ) -> tuple[MacroMap, MacroMap]:
    """(layout map: built-up share, forest share; ground map: soil, crop, brightness)."""
    cell, rows, cols = _grid(bounds, MIN_MACRO_CELL_M, MAX_MACRO_CELLS)
    fields = [fractal_noise(rng, (rows, cols), cell, w_min, w_max, slope=1.0)
              for w_min, w_max in ((40, 800), (30, 600), (60, 600), (30, 500), (10, 400))]
    urban = _smooth_mask(fields[0], params.urban_share)
    forest = _smooth_mask(fields[1], params.forest_share) * (1.0 - urban)
    soil = _smooth_mask(fields[2], 0.3, softness=0.6)
    crop = _smooth_mask(fields[3], params.crop_share, softness=0.2) * (1.0 - urban)
    brightness = 1.0 + 0.12 * fields[4]
    origin = (float(bounds[0]), float(bounds[1]))
    return (MacroMap(np.stack([urban, forest], -1).astype(np.float32), origin, cell),
            MacroMap(np.stack([soil, crop, brightness], -1).astype(np.float32), origin, cell))


def build_world(params: SceneParams, cameras: list[Camera], config: SynthConfig,
                rng: np.random.Generator) -> World:
    """Generate the world the ``cameras`` look at (everything they can see is modelled)."""
    alt = params.altitude_m
    bounds = ground_bounds(cameras, -3.0 * params.terrain_relief_m, 6.0 * alt)
    bounds = bounds + np.array([-1, -1, 1, 1]) * (0.3 * alt + 20.0)
    terrain = _make_terrain(params, bounds, rng)
    heights = terrain.heights
    layout_map, ground_map = _make_maps(params, bounds, rng)

    roads = make_roads(rng, tuple(bounds), params.road_spacing_m, params.road_width_m,
                       params.road_keep_share)

    def ground_range(xy):
        z = terrain.height_at(xy.reshape(-1, 2)).reshape(xy.shape[:-1])
        return z.min(axis=1), z.max(axis=1)

    def urban(xy):
        return layout_map.sample(xy[:, 0], xy[:, 1])[:, 0]

    def forest(xy):
        return layout_map.sample(xy[:, 0], xy[:, 1])[:, 1]

    buildings, lots, units = place_buildings(rng, params, bounds, roads, urban, ground_range)
    trees = place_trees(rng, params, bounds, roads, forest, buildings, lots, terrain.height_at)
    builder = MeshBuilder()
    add_buildings(builder, buildings)
    add_buildings(builder, units)
    objects = _object_table(rng, buildings, units, trees)
    _add_trees(builder, trees, len(buildings.a) + len(units.a), rng)
    verts, tris, tex, labels, obj = builder.build()

    f = cameras[0].K[0, 0]
    tops = [float(heights.max()) + params.tree_height_m[1]]
    if len(buildings.a):  # rooftop units rise up to 2.5 m above the eaves
        tops.append(float(np.max(buildings.eave_z + np.maximum(buildings.ridge_m, 2.5))))
    nearest = max(0.2 * alt, alt - max(tops))
    texel = max(MIN_TEXEL_M, 0.5 * nearest / (f * config.supersample))
    materials = build_materials(rng, config.texture_tile_px, texel, params.texture_scale,
                                params.palette_jitter, params.texture_contrast,
                                params.photo_detail)

    elev, azim = np.radians(params.sun_elevation_deg), np.radians(params.sun_azimuth_deg)
    sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    # Sunlit flat ground of albedo 0.2 lands at linear 0.18 (display ~0.46).
    exposure = 0.9 / (params.ambient + (1 - params.ambient) * np.sin(elev))
    return World(terrain, roads, ground_map, materials, verts, tris, tex, labels, obj, objects,
                 sun, params.ambient, float(exposure), params.noise_std_dn, bounds,
                 len(buildings.a), len(trees.height_m),
                 float(max([heights.max()] + ([verts[:, 2].max()] if len(verts) else []))))


def _add_trees(builder: MeshBuilder, trees: Trees, first_id: int, rng: np.random.Generator) -> None:
    ids = first_id + np.arange(len(trees.height_m))
    base, h, r = trees.base_xyz, trees.height_m, trees.crown_r
    con = trees.conifer
    trunk_top = base[:, 2] + np.where(con, 0.35, 0.6) * h
    add_trunks(builder, base, 0.1 + 0.02 * h, trunk_top, TRUNK, ids)
    c = np.flatnonzero(con)
    z0 = base[c, 2]
    for bottom, top, scale in ((0.2, 0.8, 1.0), (0.55, 1.0, 0.65)):  # two tiers
        add_cones(builder, base[c, :2], z0 + bottom * h[c], z0 + top * h[c], scale * r[c],
                  CROWN_CONIFER, ids[c], rng)
    d = np.flatnonzero(~con)
    rz = 0.5 * (h[d] - 0.35 * h[d])
    center = np.c_[base[d, :2], base[d, 2] + h[d] - rz]
    add_ellipsoids(builder, center, r[d], rz, CROWN_BROADLEAF, ids[d], rng)


def _object_table(rng: np.random.Generator, buildings: Buildings, units: Buildings,
                  trees: Trees) -> ObjectTable:
    """One row per building, then per rooftop unit, then per tree (matching the object ids)."""
    n_b, n_u, n_t = len(buildings.a), len(units.a), len(trees.height_m)
    n = n_b + n_u + n_t
    center = np.concatenate([buildings.center_xy, units.center_xy, trees.base_xyz[:, :2]])
    angle = np.concatenate([buildings.angle, units.angle, rng.uniform(0, 2 * np.pi, n_t)])
    ground = np.concatenate([buildings.base_z + 1.0, units.base_z, trees.base_xyz[:, 2]])
    tint = np.exp(rng.normal(0, 0.07, (n, 3)) + rng.normal(0, 0.1, (n, 1)))
    return ObjectTable(center.reshape(n, 2), angle, ground, rng.uniform(0, 500, (n, 2)), tint)
