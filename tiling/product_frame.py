"""The frame the products (LAS/LAZ cloud, DSM, orthophoto) are written in: X, Y horizontal, Z up.

Convention:
    Scene points ("world", as in ``cam_from_world``) are the file's coordinates minus the
    scene's ``world_offset`` (``pipeline.scene``). A scene point ``p`` has product coordinates
    ``ground.to_ground(p) + offset``:

    - with a CRS, the scene is already in it, so ``ground`` is axis-aligned (rotation I, see
      ``crs_ground_frame``) and ``offset = ground.origin_world + world_offset``: product
      coordinates are the file's coordinates (eastings, northings, heights);
    - without one, ``offset`` is zero: products are in the local ground frame of the cameras
      (u, v, w of ``tiling.ground``; w up, the origin at the cameras' centroid, so heights of
      the ground are negative), and their metadata says "local".

    Tile cores are rectangles in ground (u, v); in product XY they are the same rectangles
    moved by ``offset[:2]``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from tiling.ground import GroundFrame


def crs_ground_frame(cam_from_world: np.ndarray) -> GroundFrame:
    """The ground frame of a scene in a CRS: the scene's own axes (Z up), origin at the
    centroid of the camera centres. (V, 4, 4) cam_from_world -> GroundFrame."""
    T = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4, 4)
    centres = -np.einsum("vji,vj->vi", T[:, :3, :3], T[:, :3, 3])
    return GroundFrame(np.eye(3), centres.mean(axis=0))


@dataclass(frozen=True, eq=False)
class ProductFrame:
    """Ground frame plus the offset that takes ground coordinates to product coordinates.

    Fields: ``ground`` the run's ``GroundFrame``; ``offset`` (3,) float64 (see the module
    convention); ``world_offset`` (3,) float64 the scene's; ``crs_wkt`` the CRS (None: local).
    """

    ground: GroundFrame
    offset: np.ndarray
    world_offset: np.ndarray
    crs_wkt: str | None = None

    def __post_init__(self) -> None:
        for name in ("offset", "world_offset"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.isfinite(value).all():
                raise ValueError(f"ProductFrame: {name} must be 3 finite numbers, got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def build(cls, ground: GroundFrame, world_offset, crs_wkt: str | None) -> "ProductFrame":
        """The product frame of a run: CRS coordinates when ``crs_wkt``, else local ground."""
        world_offset = np.asarray(world_offset, dtype=np.float64)
        if crs_wkt is None:
            return cls(ground, np.zeros(3), world_offset, None)
        if not np.array_equal(ground.ground_from_world, np.eye(3)):
            raise ValueError("ProductFrame: a CRS needs the axis-aligned ground frame "
                             "(crs_ground_frame)")
        return cls(ground, ground.origin_world + world_offset, world_offset, crs_wkt)

    @property
    def is_local(self) -> bool:
        return self.crs_wkt is None

    def from_world(self, points_world: np.ndarray) -> np.ndarray:
        """(..., 3) scene points -> (..., 3) float64 product coordinates."""
        return self.ground.to_ground(points_world) + self.offset

    def from_file(self, points_file: np.ndarray) -> np.ndarray:
        """(..., 3) file coordinates (the merged PLY's) -> (..., 3) product coordinates."""
        return self.from_world(np.asarray(points_file, dtype=np.float64) - self.world_offset)

    def to_world(self, points_product: np.ndarray) -> np.ndarray:
        """(..., 3) product coordinates -> (..., 3) float64 scene points."""
        return self.ground.to_world(np.asarray(points_product, dtype=np.float64) - self.offset)

    def uv_to_xy(self, bounds_uv: np.ndarray) -> np.ndarray:
        """(..., 4) ground rectangles (u0, v0, u1, v1) -> product (x0, y0, x1, y1)."""
        return np.asarray(bounds_uv, dtype=np.float64) + np.tile(self.offset[:2], 2)

    def to_dict(self) -> dict:
        """JSON-friendly form (floats round-trip exactly)."""
        return {"ground": self.ground.to_dict(), "offset": self.offset.tolist(),
                "world_offset": self.world_offset.tolist(), "crs_wkt": self.crs_wkt}

    def frame_json(self) -> str:
        """The frame as JSON without the CRS (which files carry in their own CRS field): what
        the GeoTIFF tag ``D2HC_PRODUCT_FRAME`` and the LAZ's d2hc VLR hold; ``from_dict`` of
        it gives the frame back."""
        return json.dumps({k: v for k, v in self.to_dict().items() if k != "crs_wkt"})

    @classmethod
    def from_dict(cls, data: dict) -> "ProductFrame":
        return cls(GroundFrame.from_dict(data["ground"]), np.asarray(data["offset"]),
                   np.asarray(data["world_offset"]), data.get("crs_wkt"))
