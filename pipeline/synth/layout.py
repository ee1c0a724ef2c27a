"""Where buildings and trees stand: building lots between roads, trees in gardens and forests.

Convention:
    World frame: metres, z up. Lots are squares of side ``lot_m`` on a grid aligned with the
    road grid (``RoadNetwork.grid_angle_rad``); a lot holds at most one building, which fits
    inside it, so buildings never overlap. Trees keep clear of roads and buildings.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.synth.config import SceneParams
from pipeline.synth.materials import FACADES, FLAT_ROOFS, PITCHED_ROOFS
from pipeline.synth.meshes import Buildings
from pipeline.synth.roads import RoadNetwork

# Eave heights above this get ever more likely to carry a flat roof.
TALL_BUILDING_M = 12.0
BUILDING_JITTER_DEG = 3.0
# Eaves stay below this share of the flying height.
MAX_BUILDING_SHARE = 0.35
# Forest patches hold trees this many times denser than open land.
FOREST_DENSITY_FACTOR = 5.0


def _rotate(xy: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return xy @ np.array([[c, s], [-s, c]])


@dataclass(frozen=True)
class Lots:
    """The lot grid: ``origin`` (2,) of lot (0, 0)'s corner in the rotated frame, ``shape``
    (rows, cols), ``building`` (rows * cols,) index into the buildings or -1."""

    angle: float
    lot_m: float
    origin: np.ndarray
    shape: tuple[int, int]
    building: np.ndarray

    def index_of(self, xy: np.ndarray) -> np.ndarray:
        """(N,) flat lot index of world points (N, 2), -1 outside the grid."""
        ij = np.floor((_rotate(xy, -self.angle) - self.origin) / self.lot_m).astype(np.int64)
        rows, cols = self.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < cols) & (ij[:, 1] >= 0) & (ij[:, 1] < rows)
        return np.where(inside, ij[:, 1] * cols + ij[:, 0], -1)


def place_buildings(rng: np.random.Generator, params: SceneParams, bounds_xy: np.ndarray,
                    roads: RoadNetwork, urban: Callable, ground_range: Callable
                    ) -> tuple[Buildings, Lots, Buildings]:
    """Buildings on lots away from roads, built with probability occupancy x urban(xy).

    ``urban(xy) -> (N,)`` in [0, 1]; ``ground_range(xy (N, K, 2)) -> (min, max) (N,)`` terrain
    heights over each footprint's sample points. Returns (buildings, lots, rooftop units).
    """
    lot, angle = params.building_lot_m, roads.grid_angle_rad
    x0, y0, x1, y1 = bounds_xy
    corners = _rotate(np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]), -angle)
    origin = corners.min(axis=0) - rng.uniform(0, lot, 2)
    cols, rows = np.ceil((corners.max(axis=0) - origin) / lot).astype(int)
    ii, jj = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    centers = _rotate(origin + lot * (np.stack([jj.ravel(), ii.ravel()], 1) + 0.5), angle)
    _, beyond, _, _ = roads.nearest(centers)
    clear = beyond > 0.72 * lot + 1.0
    built = clear & (rng.uniform(size=len(centers)) < params.building_occupancy * urban(centers))
    sel = np.flatnonzero(built)
    num = sel.size

    frac_long = rng.uniform(0.45, 0.85, num)
    frac_short = rng.uniform(0.35, 1.0, num) * frac_long
    a, b = 0.5 * lot * frac_long, 0.5 * lot * np.maximum(frac_short, 0.3)
    turn = rng.integers(0, 2, num) * (np.pi / 2)
    bangle = angle + turn + np.radians(rng.uniform(-1, 1, num) * BUILDING_JITTER_DEG)
    h_lo, h_hi = params.building_height_m
    h_hi = max(h_lo, min(h_hi, MAX_BUILDING_SHARE * params.altitude_m))
    height = h_lo + (h_hi - h_lo) * rng.uniform(size=num) ** 2
    tall = np.clip((height - TALL_BUILDING_M) / 20.0, 0.0, 1.0)
    flat_p = params.flat_roof_share + (1 - params.flat_roof_share) * tall
    roof = np.where(rng.uniform(size=num) < flat_p, 0,
                    np.where(rng.uniform(size=num) < params.hipped_share, 2, 1))
    pitch = np.radians(rng.uniform(*params.roof_pitch_deg, num))
    ridge = np.where(roof == 0, 0.0, b * np.tan(pitch))
    cen = centers[sel]
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [0, 0]], np.float64)
    c, s = np.cos(bangle)[:, None], np.sin(bangle)[:, None]
    lx, ly = local[None, :, 0] * a[:, None], local[None, :, 1] * b[:, None]
    samples = np.stack([c * lx - s * ly, s * lx + c * ly], -1) + cen[:, None]
    g_min, g_max = ground_range(samples)
    wall_tex = rng.choice(FACADES, num)
    roof_tex = np.where(roof == 0, rng.choice(FLAT_ROOFS, num), rng.choice(PITCHED_ROOFS, num))
    buildings = Buildings(cen, a, b, bangle, g_min - 1.0, g_max + height, ridge, roof,
                          wall_tex, roof_tex, np.arange(num))
    lot_building = np.full(len(centers), -1)
    lot_building[sel] = np.arange(num)
    lots = Lots(float(angle), float(lot), origin, (int(rows), int(cols)), lot_building)
    return buildings, lots, _rooftop_units(rng, buildings, num)


def _rooftop_units(rng: np.random.Generator, bld: Buildings, first_id: int) -> Buildings:
    """Small boxes (plant rooms, vents) on about half of the flat roofs."""
    host = np.flatnonzero((bld.roof == 0) & (bld.b > 3.0) & (rng.uniform(size=len(bld.a)) < 0.5))
    n = host.size
    a = rng.uniform(0.75, 2.0, n)
    b = np.minimum(rng.uniform(0.75, 2.0, n), a)
    lim_a, lim_b = np.maximum(bld.a[host] - a - 0.5, 0), np.maximum(bld.b[host] - b - 0.5, 0)
    off = np.stack([rng.uniform(-1, 1, n) * lim_a, rng.uniform(-1, 1, n) * lim_b], 1)
    c, s = np.cos(bld.angle[host]), np.sin(bld.angle[host])
    cen = bld.center_xy[host] + np.stack([c * off[:, 0] - s * off[:, 1],
                                          s * off[:, 0] + c * off[:, 1]], 1)
    top = bld.eave_z[host]
    tex = rng.choice(FLAT_ROOFS, n)
    return Buildings(cen, a, b, bld.angle[host], top - 0.2, top + rng.uniform(1.0, 2.5, n),
                     np.zeros(n), np.zeros(n, np.int64), tex, tex, first_id + np.arange(n))


@dataclass(frozen=True)
class Trees:
    """T trees: ``base_xyz`` (T, 3), ``height_m`` (T,), ``conifer`` (T,) bool, ``crown_r`` (T,)."""

    base_xyz: np.ndarray
    height_m: np.ndarray
    conifer: np.ndarray
    crown_r: np.ndarray


def place_trees(rng: np.random.Generator, params: SceneParams, bounds_xy: np.ndarray,
                roads: RoadNetwork, forest: Callable, buildings: Buildings, lots: Lots,
                ground_z: Callable) -> Trees:
    """Trees at ``tree_density_per_ha`` on average, ``FOREST_DENSITY_FACTOR`` denser where
    ``forest(xy) -> (N,)`` is 1, none on roads or within their crown radius of a building."""
    x0, y0, x1, y1 = bounds_xy
    area_ha = (x1 - x0) * (y1 - y0) / 1e4
    boost = FOREST_DENSITY_FACTOR / (1.0 + (FOREST_DENSITY_FACTOR - 1.0) * params.forest_share)
    count = rng.poisson(params.tree_density_per_ha * area_ha * boost)
    xy = rng.uniform([x0, y0], [x1, y1], (count, 2))
    density = (1.0 + (FOREST_DENSITY_FACTOR - 1.0) * forest(xy)) / FOREST_DENSITY_FACTOR
    xy = xy[rng.uniform(size=len(xy)) < density]
    n = len(xy)
    h_lo, h_hi = params.tree_height_m
    height = rng.uniform(h_lo, h_hi, n)
    conifer = rng.uniform(size=n) < params.conifer_share
    crown_r = height * np.where(conifer, rng.uniform(0.15, 0.25, n), rng.uniform(0.25, 0.4, n))
    _, beyond, _, _ = roads.nearest(xy)
    keep = beyond > crown_r + 0.5
    lot = lots.index_of(xy)
    bidx = np.where(lot >= 0, lots.building[np.maximum(lot, 0)], -1)
    has = bidx >= 0
    rel = xy[has] - buildings.center_xy[bidx[has]]
    ang = buildings.angle[bidx[has]]
    lx = np.abs(np.cos(ang) * rel[:, 0] + np.sin(ang) * rel[:, 1])
    ly = np.abs(-np.sin(ang) * rel[:, 0] + np.cos(ang) * rel[:, 1])
    r = crown_r[has] + 0.5
    keep[has] &= (lx > buildings.a[bidx[has]] + r) | (ly > buildings.b[bidx[has]] + r)
    xy, height, conifer, crown_r = xy[keep], height[keep], conifer[keep], crown_r[keep]
    base = np.c_[xy, ground_z(xy) - 0.3]
    return Trees(base, height, conifer, crown_r)
