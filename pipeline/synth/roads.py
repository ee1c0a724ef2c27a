"""Road network: straight roads as infinite lines painted on the terrain.

Convention:
    Road k is the set of world points whose xy satisfy ``normals[k] . xy = offsets[k]``, widened
    by ``half_widths[k]`` on each side. Along a road, u is ``tangent . xy`` with
    ``tangent = (-n_y, n_x)``; across it, v is the signed distance ``n . xy - offset``.
    Lengths are metres. Roads are painted (albedo only): they follow the terrain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.textures import box_filtered_pulse

MARKING_WIDTH_M = 0.15
DASH_PERIOD_M = 9.0
DASH_DUTY = 1.0 / 3.0
# Roads narrower than this get no centre line.
CENTRE_LINE_MIN_WIDTH_M = 6.0


def _band_coverage(x: np.ndarray, lo, hi, width: np.ndarray) -> np.ndarray:
    """Share of ``[x - width / 2, x + width / 2]`` inside ``[lo, hi]`` (a box-filtered band)."""
    overlap = np.minimum(x + 0.5 * width, hi) - np.maximum(x - 0.5 * width, lo)
    return np.clip(overlap / width, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """``normals`` (L, 2) unit, ``offsets`` (L,), ``half_widths`` (L,) metres; ``grid_angle_rad``
    is the direction of the road grid (buildings align with it)."""

    normals: np.ndarray
    offsets: np.ndarray
    half_widths: np.ndarray
    grid_angle_rad: float

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For (N, 2) points: index of the road whose edge is nearest (most inside), the
        distance beyond that road's edge (negative inside the road), u along it and v across it.
        With no roads: index -1 and infinite distance."""
        xy = np.asarray(xy, np.float64)
        n = len(xy)
        # Only roads passing near the points' bounding box can be the nearest.
        lines = np.arange(len(self.offsets))
        if n and lines.size:
            lo, hi = xy.min(axis=0), xy.max(axis=0)
            centre_dist = np.abs(self.normals @ (0.5 * (lo + hi)) - self.offsets)
            near = centre_dist - self.half_widths <= 0.5 * np.linalg.norm(hi - lo)
            if not near.any():
                near = centre_dist - self.half_widths == np.min(centre_dist - self.half_widths)
            lines = lines[near]
        if n == 0 or lines.size == 0:
            inf = np.full(n, np.inf)
            return np.full(n, -1), inf, np.zeros(n), inf
        normals = self.normals[lines]
        v_all = (xy[:, 0, None] * normals[:, 0] + xy[:, 1, None] * normals[:, 1]
                 - self.offsets[lines])  # (N, L')
        beyond = np.abs(v_all) - self.half_widths[lines]
        pick = np.argmin(beyond, axis=1)
        rows = np.arange(n)
        idx = lines[pick]
        u = xy[:, 1] * self.normals[idx, 0] - xy[:, 0] * self.normals[idx, 1]
        return idx, beyond[rows, pick], u, v_all[rows, pick]

    def paint(self, xy: np.ndarray, footprint_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Anti-aliased coverage in [0, 1] of asphalt and of white markings, (N,) each."""
        idx, beyond, u, v = self.nearest(xy)
        fp = np.maximum(footprint_m, 1e-3)
        road = np.clip(0.5 - beyond / fp, 0.0, 1.0)
        if len(self.offsets) == 0:
            return road, np.zeros_like(road)
        hw = self.half_widths[idx]
        width = np.maximum(fp, 1e-3)

        def across(centre):
            return _band_coverage(v, centre - 0.5 * MARKING_WIDTH_M, centre + 0.5 * MARKING_WIDTH_M,
                                  width)

        dashes = box_filtered_pulse(u, DASH_PERIOD_M, DASH_DUTY, width)
        centre = across(0.0) * dashes * (hw * 2 >= CENTRE_LINE_MIN_WIDTH_M)
        edge_at = hw - 0.4
        edges = np.maximum(across(edge_at), across(-edge_at))
        marking = np.clip(centre + edges, 0.0, 1.0) * road
        return road, marking


def make_roads(rng: np.random.Generator, bounds_xy: tuple[float, float, float, float],
               spacing_m: float, width_m: float, keep_share: float) -> RoadNetwork:
    """A jittered road grid over ``bounds_xy`` = (x_min, y_min, x_max, y_max), a share
    ``keep_share`` of its lines kept, plus up to two diagonal roads."""
    x0, y0, x1, y1 = bounds_xy
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    angle = rng.uniform(0.0, np.pi / 2)
    normals, offsets = [], []
    for theta in (angle, angle + np.pi / 2):
        normal = np.array([np.cos(theta), np.sin(theta)])
        proj = corners @ normal
        pos = proj.min() + rng.uniform(0.0, spacing_m)
        while pos < proj.max():
            if rng.uniform() < keep_share:
                normals.append(normal)
                offsets.append(pos)
            pos += spacing_m * rng.uniform(0.7, 1.3)
    for _ in range(rng.poisson(0.6) if keep_share > 0 else 0):
        theta = rng.uniform(0.0, np.pi)
        normal = np.array([np.cos(theta), np.sin(theta)])
        point = rng.uniform([x0, y0], [x1, y1])
        normals.append(normal)
        offsets.append(point @ normal)
    count = len(offsets)
    half_widths = 0.5 * width_m * rng.uniform(0.8, 1.2, count)
    return RoadNetwork(np.array(normals, np.float64).reshape(count, 2),
                       np.array(offsets, np.float64), half_widths, float(angle))
