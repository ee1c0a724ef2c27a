"""Ground-truth orthophoto and DSM of a synthetic world, for evaluating the pipeline's rasters.

``truth_rasters`` casts vertical rays down onto the world at given cell centres; the top surface
height is the first hit's z and the colour is what a perfect nadir orthophoto shows: the
renderer's radiance (``render._radiance``: the same albedo, sun, ambient light and cast shadows
that every view sees) in the *clean* colour path, i.e. clipped to [0, 1] and gamma-encoded but
without any view's gain, white balance, sensor noise or JPEG coding (the colours
``writer.py`` gives the ground-truth points). ``truth_rasters_for_scene`` rebuilds the world of a
written scene from its ``synth_meta.json``.

Convention:
    World frame of ``pipeline.synth.world``: metres, z up. ``xy`` (H, W, 2) holds the world
    x, y of each cell centre (any layout; rows need not run along an axis). Height and validity
    come from the single ray through the centre; colour is the mean linear radiance of
    ``supersample x supersample`` rays at offsets ``((k + 0.5) / s - 0.5) * cell_m`` along world
    x and y around the centre, then clipped and gamma-encoded, as the renderer anti-aliases a
    pixel. Texture lookups use the footprint a camera with ground sample distance ``cell_m``
    would have (``cell_m / supersample`` per ray, stretched on steep faces as in the renderer).
    Cells whose centre ray hits nothing (outside the modelled area) are invalid: height NaN,
    colour 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from configs.loader import build_dataclass
from pipeline.synth.config import SynthConfig
from pipeline.synth.render import GAMMA, _cast, _radiance
from pipeline.synth.world import World
from pipeline.synth.writer import FORMAT_VERSION, META_FILE, make_scene

# Rays start this far above the world's highest vertex.
START_ABOVE_M = 1.0
# Radiance is evaluated from virtual origins this far above each hit (see ``_shade``).
SHADE_DISTANCE_M = 1.0
# Rays cast at once (bounds the temporaries).
CHUNK_RAYS = 1 << 20


def _shade(world: World, points: np.ndarray, hits: dict, cell_m: float, supersample: int,
           shadows: bool) -> np.ndarray:
    """(n, 3) float32 linear radiance of downward rays that hit ``points`` (n, 3) with ``hits``.

    ``_radiance`` derives the texture footprint from the hit distance and a focal length; for
    vertical rays the distance from the start height is meaningless, so each ray is restated as
    starting ``SHADE_DISTANCE_M`` above its hit with focal ``SHADE_DISTANCE_M / cell_m``,
    giving the footprint of a camera of GSD ``cell_m``.
    """
    n = len(points)
    dirs = np.tile(np.array([0.0, 0.0, -1.0]), (n, 1))
    origins = points + np.array([0.0, 0.0, SHADE_DISTANCE_M])
    restated = dict(hits, t_hit=np.full(n, SHADE_DISTANCE_M, np.float32))
    return _radiance(world, origins, dirs, restated, SHADE_DISTANCE_M / cell_m, supersample,
                     shadows)


def _cast_down(world: World, xy: np.ndarray, cell_m: float, supersample: int, shadows: bool,
               with_color: bool) -> tuple[np.ndarray, np.ndarray]:
    """(heights (n,) float64, NaN on a miss; linear radiance (n, 3) float32, 0 on a miss)."""
    n = len(xy)
    top = world.top_z + START_ABOVE_M
    origins = np.c_[xy, np.full(n, top)]
    dirs = np.tile(np.array([0.0, 0.0, -1.0]), (n, 1))
    hits = _cast(world, origins, dirs)
    hit = np.flatnonzero(np.isfinite(hits["t_hit"]))
    heights = np.full(n, np.nan)
    heights[hit] = top - hits["t_hit"][hit].astype(np.float64)
    radiance = np.zeros((n, 3), np.float32)
    if with_color and hit.size:
        points = np.c_[xy[hit], heights[hit]]
        radiance[hit] = _shade(world, points, {k: v[hit] for k, v in hits.items()}, cell_m,
                               supersample, shadows)
    return heights, radiance


def grid_cell_m(xy: np.ndarray) -> float:
    """Cell size of a grid of cell centres ``xy`` (H, W, 2): the geometric mean of the median
    spacing along rows and along columns (the one there is when H or W is 1)."""
    steps = [float(np.median(np.linalg.norm(np.diff(xy, axis=axis), axis=-1)))
             for axis in (0, 1) if xy.shape[axis] > 1]
    if not steps:
        raise ValueError("a single cell has no grid spacing: pass cell_m")
    return float(np.exp(np.mean(np.log(steps))))


def truth_rasters(world: World, xy, cell_m: float | None = None, supersample: int = 2,
                  shadows: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth orthophoto and DSM at cell centres ``xy`` (H, W, 2) float64 (module doc).

    ``cell_m``: the raster's cell size in metres (texture footprint and supersampling extent);
    None takes it from the grid (``grid_cell_m``), which needs ``xy`` to be a regular grid.
    Returns ``(rgb (H, W, 3) uint8, height (H, W) float64 metres (NaN where invalid),
    valid (H, W) bool)``.
    """
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise ValueError(f"xy must be (H, W, 2), got shape {xy.shape}")
    if cell_m is None:
        cell_m = grid_cell_m(xy)
    if not cell_m > 0 or not np.isfinite(cell_m):
        raise ValueError(f"cell_m must be a positive number of metres, got {cell_m}")
    if isinstance(supersample, bool) or not isinstance(supersample, int) or supersample < 1:
        raise ValueError(f"supersample must be an integer >= 1, got {supersample!r}")
    H, W = xy.shape[:2]
    flat = xy.reshape(-1, 2)
    s = supersample
    offsets = ((np.arange(s) + 0.5) / s - 0.5) * cell_m
    sub = np.stack(np.meshgrid(offsets, offsets, indexing="xy"), -1).reshape(-1, 2)  # (s*s, 2)
    heights = np.empty(len(flat))
    radiance = np.empty((len(flat), 3), np.float32)
    step = max(1, CHUNK_RAYS // len(sub))
    for start in range(0, len(flat), step):
        cells = flat[start:start + step]
        heights[start:start + step], centre = _cast_down(world, cells, cell_m, s, shadows,
                                                         with_color=s == 1)
        if s > 1:
            rays = (cells[:, None, :] + sub[None]).reshape(-1, 2)
            _, sub_radiance = _cast_down(world, rays, cell_m, s, shadows, with_color=True)
            centre = sub_radiance.reshape(len(cells), len(sub), 3).mean(axis=1)
        radiance[start:start + step] = centre
    valid = np.isfinite(heights)
    clean = np.clip(radiance, 0.0, 1.0) ** (1.0 / GAMMA)
    rgb = np.where(valid[:, None], np.rint(clean * 255), 0).astype(np.uint8)
    return rgb.reshape(H, W, 3), heights.reshape(H, W), valid.reshape(H, W)


def scene_world(scene_dir: str | Path) -> tuple[World, SynthConfig, dict]:
    """(world, config, metadata) of a scene written by ``synthesize_scene``, rebuilt from its
    ``synth_meta.json`` (seed, view count, image size, config); ValueError when the rebuilt
    world differs from the one recorded (e.g. the generator changed since)."""
    path = Path(scene_dir) / META_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no synthetic-scene metadata (not a scene written by "
                                "`d2hc synth`?)")
    meta = json.loads(path.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {meta.get('format_version')!r}, this "
                         f"generator writes {FORMAT_VERSION}")
    config = build_dataclass(SynthConfig, meta["config"], where=f"{path}: config")
    scene = make_scene(int(meta["num_views"]), tuple(meta["image_size"]), int(meta["seed"]),
                       config)
    world = scene.world
    rebuilt = {"num_buildings": world.num_buildings, "num_trees": world.num_trees,
               "world_bounds_xy": world.bounds_xy, "sun_dir": world.sun_dir,
               "altitude_m": scene.params.altitude_m}
    for key, value in rebuilt.items():
        if not np.allclose(value, meta[key], rtol=1e-9, atol=1e-9):
            raise ValueError(f"{path}: the rebuilt world has {key} = {np.asarray(value).tolist()}"
                             f", the scene recorded {meta[key]} (generator changed since the "
                             "scene was written?)")
    return world, config, meta


def truth_rasters_for_scene(scene_dir: str | Path, xy, cell_m: float | None = None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``truth_rasters`` of the written scene ``scene_dir`` at cell centres ``xy`` (H, W, 2)
    (cell size ``cell_m``, None: from the grid), with the scene's supersampling and shadow
    settings (``scene_world`` rebuilds its world)."""
    world, config, _ = scene_world(scene_dir)
    return truth_rasters(world, xy, cell_m, config.supersample, config.shadows)
