"""Triangle meshes of buildings (flat, gabled, hipped roofs) and trees, built for many at once.

Convention:
    World frame: metres, z up. A building's local frame has x along its length (half length
    ``a``), y across (half width ``b <= a``), z up from its base; it is rotated by ``angle``
    about z and placed at its footprint centre. Triangles wind counter-clockwise seen from
    outside, so ``(v1 - v0) x (v2 - v0)`` points outwards. Every triangle carries a texture id,
    a semantic label (``materials.LABEL``) and the id of its object (building or tree), whose
    per-object attributes (``ObjectTable``) give texture offsets and tints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.synth.materials import LABEL

# Box corners in footprint order (counter-clockwise from above): signs of (x / a, y / b).
_CORNERS = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
# Walls: for corner i, the quad (bottom i, bottom i+1, top i+1, top i). Bottom i = i, top i = 4 + i.
_WALLS = np.array([t for i in range(4) for t in
                   ((i, (i + 1) % 4, 4 + (i + 1) % 4), (i, 4 + (i + 1) % 4, 4 + i))])
_FLAT_TOP = np.array([(4, 5, 6), (4, 6, 7)])
# Pitched roof with ridge vertices 8 (x < 0 end) and 9: two long slopes, then the two ends.
_SLOPES = np.array([(4, 5, 9), (4, 9, 8), (6, 7, 8), (6, 8, 9)])
_ENDS = np.array([(7, 4, 8), (5, 6, 9)])


@dataclass
class MeshBuilder:
    """Accumulates triangle soups of many objects; ``build`` concatenates them."""

    vertices: list = field(default_factory=list)
    triangles: list = field(default_factory=list)
    textures: list = field(default_factory=list)
    labels: list = field(default_factory=list)
    objects: list = field(default_factory=list)
    count: int = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, textures: np.ndarray,
            labels: np.ndarray, object_ids: np.ndarray) -> None:
        """Add B objects sharing one topology.

        Args:
            vertices: (B, nv, 3) world positions.
            triangles: (nt, 3) indices into one object's nv vertices.
            textures: (B, nt) or (nt,) texture ids; labels: (nt,) label ids.
            object_ids: (B,) object id of each object.
        """
        num, nv = vertices.shape[:2]
        if num == 0:
            return
        nt = len(triangles)
        offsets = self.count + nv * np.arange(num)
        self.vertices.append(vertices.reshape(-1, 3))
        self.triangles.append((triangles[None] + offsets[:, None, None]).reshape(-1, 3))
        self.textures.append(np.broadcast_to(textures, (num, nt)).reshape(-1))
        self.labels.append(np.broadcast_to(labels, (num, nt)).reshape(-1))
        self.objects.append(np.repeat(object_ids, nt))
        self.count += num * nv

    def build(self) -> tuple[np.ndarray, ...]:
        """(vertices (N, 3) float64, triangles (T, 3) int64, texture (T,) uint8,
        label (T,) uint8, object (T,) int32)."""
        if not self.triangles:
            return (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint8),
                    np.zeros(0, np.uint8), np.zeros(0, np.int32))
        return (np.concatenate(self.vertices), np.concatenate(self.triangles).astype(np.int64),
                np.concatenate(self.textures).astype(np.uint8),
                np.concatenate(self.labels).astype(np.uint8),
                np.concatenate(self.objects).astype(np.int32))


def _place(local: np.ndarray, center_xy: np.ndarray, angle: np.ndarray, base_z: np.ndarray):
    """(B, nv, 3) local vertices rotated by ``angle`` (B,) about z and moved to the centres."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x, y = local[..., 0], local[..., 1]
    out = np.empty_like(local)
    out[..., 0] = c * x - s * y + center_xy[:, None, 0]
    out[..., 1] = s * x + c * y + center_xy[:, None, 1]
    out[..., 2] = local[..., 2] + base_z[:, None]
    return out


@dataclass(frozen=True)
class Buildings:
    """B buildings: footprint centre (B, 2), half sizes ``a >= b`` (B,), ``angle`` (B,) rad,
    ``base_z`` (B,) bottom of the walls (below ground), ``eave_z`` (B,), ``ridge_m`` (B,) ridge
    height above the eaves (0 for flat), ``roof`` (B,) 0 flat / 1 gabled / 2 hipped, texture ids
    ``wall_tex`` and ``roof_tex`` (B,), object ids (B,)."""

    center_xy: np.ndarray
    a: np.ndarray
    b: np.ndarray
    angle: np.ndarray
    base_z: np.ndarray
    eave_z: np.ndarray
    ridge_m: np.ndarray
    roof: np.ndarray
    wall_tex: np.ndarray
    roof_tex: np.ndarray
    object_ids: np.ndarray


def add_buildings(builder: MeshBuilder, bld: Buildings) -> None:
    """Append the walls and roofs of all buildings to ``builder``."""
    height = bld.eave_z - bld.base_z
    for roof in (0, 1, 2):
        sel = np.flatnonzero(bld.roof == roof)
        if sel.size == 0:
            continue
        a, b, h = bld.a[sel], bld.b[sel], height[sel]
        local = np.zeros((sel.size, 10, 3))
        local[:, :4, :2] = _CORNERS * np.stack([a, b], 1)[:, None]
        local[:, 4:8, :2] = local[:, :4, :2]
        local[:, 4:8, 2] = h[:, None]
        ridge_half = a if roof == 1 else a - b
        local[:, 8, 0], local[:, 9, 0] = -ridge_half, ridge_half
        local[:, 8:, 2] = (h + bld.ridge_m[sel])[:, None]
        if roof == 0:
            tris, top = np.r_[_WALLS, _FLAT_TOP], np.full(2, LABEL["flat_roof"])
        else:
            tris = np.r_[_WALLS, _SLOPES, _ENDS]
            ends = LABEL["wall"] if roof == 1 else LABEL["pitched_roof"]
            top = np.r_[np.full(4, LABEL["pitched_roof"]), np.full(2, ends)]
        labels = np.r_[np.full(len(_WALLS), LABEL["wall"]), top]
        tex = np.where(labels[None] == LABEL["wall"], bld.wall_tex[sel, None],
                       bld.roof_tex[sel, None])
        verts = _place(local, bld.center_xy[sel], bld.angle[sel], bld.base_z[sel])
        builder.add(verts, tris, tex, labels, bld.object_ids[sel])


def _ring(segments: int) -> tuple[np.ndarray, np.ndarray]:
    phi = 2 * np.pi * np.arange(segments) / segments
    return np.cos(phi), np.sin(phi)


def add_trunks(builder: MeshBuilder, base_xyz: np.ndarray, radius: np.ndarray, top_z: np.ndarray,
               texture: int, object_ids: np.ndarray, segments: int = 6) -> None:
    """Open prisms of ``segments`` sides from ``base_xyz`` (B, 3) up to ``top_z`` (B,)."""
    if len(object_ids) == 0:
        return
    c, s = _ring(segments)
    num = len(base_xyz)
    local = np.zeros((num, 2 * segments, 3))
    local[:, :segments, 0] = local[:, segments:, 0] = c * radius[:, None]
    local[:, :segments, 1] = local[:, segments:, 1] = s * radius[:, None]
    local[:, segments:, 2] = (top_z - base_xyz[:, 2])[:, None]
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = np.r_[np.stack([i, j, segments + j], 1), np.stack([i, segments + j, segments + i], 1)]
    verts = _place(local, base_xyz[:, :2], np.zeros(num), base_xyz[:, 2])
    builder.add(verts, tris, np.full(len(tris), texture), np.full(len(tris), LABEL["tree"]),
                object_ids)


def add_cones(builder: MeshBuilder, center_xy: np.ndarray, bottom_z: np.ndarray, top_z: np.ndarray,
              radius: np.ndarray, texture: int, object_ids: np.ndarray, rng: np.random.Generator,
              segments: int = 10) -> None:
    """Closed cones (conifer crown tiers) with a slightly irregular base ring."""
    if len(object_ids) == 0:
        return
    c, s = _ring(segments)
    num = len(center_xy)
    r = radius[:, None] * rng.uniform(0.85, 1.15, (num, segments))
    local = np.zeros((num, segments + 2, 3))
    local[:, :segments, 0], local[:, :segments, 1] = c * r, s * r
    local[:, segments, 2] = (top_z - bottom_z)
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = np.r_[np.stack([i, j, np.full(segments, segments)], 1),
                 np.stack([j, i, np.full(segments, segments + 1)], 1)]
    verts = _place(local, center_xy, rng.uniform(0, 2 * np.pi, num), bottom_z)
    builder.add(verts, tris, np.full(len(tris), texture), np.full(len(tris), LABEL["tree"]),
                object_ids)


def add_ellipsoids(builder: MeshBuilder, center_xyz: np.ndarray, radius_xy: np.ndarray,
                   radius_z: np.ndarray, texture: int, object_ids: np.ndarray,
                   rng: np.random.Generator, segments: int = 8, rings: int = 4) -> None:
    """Lumpy low-poly ellipsoids (broadleaf crowns): poles plus ``rings - 1`` latitude rings."""
    if len(object_ids) == 0:
        return
    c, s = _ring(segments)
    num = len(center_xyz)
    theta = np.pi * np.arange(1, rings) / rings  # polar angle of each ring
    lumps = rng.uniform(0.8, 1.2, (num, rings - 1, segments))
    local = np.zeros((num, (rings - 1) * segments + 2, 3))
    ring_xy = (np.sin(theta)[None, :, None] * lumps) * radius_xy[:, None, None]
    local[:, :-2, 0] = (ring_xy * c).reshape(num, -1)
    local[:, :-2, 1] = (ring_xy * s).reshape(num, -1)
    ring_z = np.cos(theta)[None, :, None] * lumps * radius_z[:, None, None]
    local[:, :-2, 2] = ring_z.reshape(num, -1)
    local[:, -2, 2], local[:, -1, 2] = radius_z, -radius_z
    top, bottom = (rings - 1) * segments, (rings - 1) * segments + 1
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = [np.stack([i, j, np.full(segments, top)], 1)]
    for k in range(rings - 2):
        up, down = k * segments, (k + 1) * segments
        tris += [np.stack([up + i, down + i, down + j], 1), np.stack([up + i, down + j, up + j], 1)]
    last = (rings - 2) * segments
    tris.append(np.stack([last + i, np.full(segments, bottom), last + j], 1))
    tris = np.concatenate(tris)
    verts = _place(local, center_xyz[:, :2], rng.uniform(0, 2 * np.pi, num), center_xyz[:, 2])
    builder.add(verts, tris, np.full(len(tris), texture), np.full(len(tris), LABEL["tree"]),
                object_ids)
