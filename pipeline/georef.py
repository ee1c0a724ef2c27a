"""Coordinate reference systems of scenes: whether a scene's coordinates can be in a CRS.

``scene.crs`` says the scene's coordinates are already in a projected CRS. A model in its own
SfM frame (a few units around the origin) stamped with a UTM zone would put the products
thousands of kilometres from the survey, so ``check_scene_in_crs`` refuses a CRS whose area of
use (pyproj's, in degrees of longitude and latitude) does not hold the scene's camera centres.

Convention: points are file coordinates (``Scene.to_file_coordinates``: the scene's own
coordinates plus its ``world_offset``), X east and Y north in the CRS's metres.
"""

from __future__ import annotations

import numpy as np

AREA_MARGIN_DEG = 0.5
"""How far outside the CRS's area of use (degrees) camera centres may lie: a block that crosses
a UTM zone's edge is still mapped in that zone, an SfM frame near (0, 0) is not."""


def check_scene_in_crs(centers_file: np.ndarray, crs: str, where: str = "scene.crs") -> None:
    """ValueError (one line) unless every point of ``centers_file`` (N, 3) lies within the area
    of use of ``crs`` (widened by ``AREA_MARGIN_DEG``). A CRS without an area of use (a custom
    proj string) is only checked for points it cannot project back to longitude and latitude."""
    import pyproj

    parsed = pyproj.CRS.from_user_input(crs)
    xy = np.asarray(centers_file, dtype=np.float64)[:, :2]
    to_lonlat = pyproj.Transformer.from_crs(parsed, parsed.geodetic_crs, always_xy=True)
    lon, lat = to_lonlat.transform(xy[:, 0], xy[:, 1], errcheck=False)
    lon, lat = np.asarray(lon, dtype=np.float64), np.asarray(lat, dtype=np.float64)
    span = (f"x {xy[:, 0].min():.1f}..{xy[:, 0].max():.1f}, "
            f"y {xy[:, 1].min():.1f}..{xy[:, 1].max():.1f}")
    hint = ("; leave scene.crs unset (products in a local ground frame) or georeference the "
            "model first (a model in its own SfM frame is in no CRS)")
    if not (np.isfinite(lon).all() and np.isfinite(lat).all()):
        raise ValueError(f"{where}: {crs!r} ({parsed.name}) cannot map the scene's camera centres "
                         f"({span}) to longitude and latitude{hint}")
    area = parsed.area_of_use
    if area is None:
        return
    m = AREA_MARGIN_DEG
    inside = ((lon >= area.west - m) & (lon <= area.east + m)
              & (lat >= area.south - m) & (lat <= area.north + m))
    if not inside.all():
        raise ValueError(
            f"{where}: {crs!r} ({parsed.name}) is used within longitude {area.west:g}..{area.east:g}"
            f", latitude {area.south:g}..{area.north:g}, but {int((~inside).sum())} of "
            f"{len(inside)} camera centres ({span}) map to longitude {lon.min():.2f}..{lon.max():.2f}"
            f", latitude {lat.min():.2f}..{lat.max():.2f}: the scene's coordinates are not in that "
            f"CRS{hint}")
