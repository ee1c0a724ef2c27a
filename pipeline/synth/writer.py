"""Write a synthetic survey in the BlendedMVS layout, with exact ground truth.

Layout under ``out_dir``::

    blended_images/%08d.jpg        rendered images (RGB, JPEG)
    cams/%08d_cam.txt              cam_from_world, K, DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX
    cams/pair.txt                  source views from ``pipeline.scene.view_selection`` on tie points
    rendered_depth_maps/%08d.pfm   exact depth (camera z, metres), 0 where no surface
    gt_points.ply                  surface points the cameras see (one per voxel), with colours
    synth_meta.json                seed, config, drawn parameters, GSD, bounds, counts

Depth range of a view: the ``depth_range_percentiles`` of its own ground-truth depths widened by
``depth_range_margin`` (defaults 0 / 100 and 5%: every surface pixel lies inside the range).
Tie points: ``tie_points_per_view`` random surface pixels of each view back-projected with
their true depth; a tie point is observed by every view whose depth map agrees with it
(``observe.VisibilityIndex``).

Ground-truth cloud: every surface pixel of every view back-projected with its true depth; the
first point in each voxel of ``gt_voxel_gsd`` nadir GSDs is kept, so points lie exactly on
surfaces (the voxel doubles while the cloud would exceed ``gt_max_points``; ``gt_voxel_m`` in
the metadata is the size used). Colours are the pixels' before the view's gain and noise;
float32 xyz and uchar rgb. The nadir ground sample distance (GSD) is
``altitude / focal``, in metres per pixel.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from configs.loader import to_dict
from pipeline.image_io import write_image
from pipeline.io.atomic import atomic_path, write_text_atomic
from pipeline.io.mvsnet_cam import write_cam_file, write_pair_file
from pipeline.io.pfm import write_pfm
from pipeline.synth.config import SceneParams, SynthConfig, sample_scene_params
from pipeline.synth.flight import Camera, plan_flight
from pipeline.synth.observe import (VisibilityIndex, VoxelSampler, backproject, depth_range,
                                    sample_pixels)
from pipeline.synth.render import RenderedView, render_view
from pipeline.synth.world import World, build_world
from pipeline.scene.view_selection import select_views

log = logging.getLogger(__name__)

META_FILE = "synth_meta.json"
GT_POINTS_FILE = "gt_points.ply"
FORMAT_VERSION = 1
# (folder, pattern) of the per-view files a scene consists of.
SCENE_FILES = (("blended_images", "*.jpg"), ("cams", "*_cam.txt"),
               ("rendered_depth_maps", "*.pfm"))


@dataclass(frozen=True, eq=False)
class SynthScene:
    """An in-memory scene: what was drawn, the cameras and the world they look at."""

    seed: int
    config: SynthConfig
    params: SceneParams
    cameras: list[Camera]
    world: World

    @property
    def gsd_m(self) -> float:
        """Nadir ground sample distance: metres per pixel on the mean ground level."""
        return self.params.altitude_m / float(self.cameras[0].K[0, 0])


def _streams(seed: int) -> list[np.random.Generator]:
    """Independent generators for: parameters, flight plan, world, tie points."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)]


def make_scene(num_views: int, size: tuple[int, int], seed: int,
               config: SynthConfig | None = None) -> SynthScene:
    """Draw the parameters, flight plan and world of scene ``seed`` (nothing is rendered).

    Independent random streams per stage: the drawn parameters depend only on the seed.
    """
    config = config or SynthConfig()
    width, height = size
    if width < 8 or height < 8:
        raise ValueError(f"image size must be at least 8x8, got {width}x{height}")
    params_rng, flight_rng, world_rng, _ = _streams(seed)
    params = sample_scene_params(config, params_rng)
    cameras = plan_flight(params, num_views, (width, height), flight_rng)
    world = build_world(params, cameras, config, world_rng)
    return SynthScene(seed, config, params, cameras, world)


def synthesize_scene(out_dir: str | Path, num_views: int, size: tuple[int, int] = (768, 576),
                     seed: int = 0, config: SynthConfig | None = None) -> Path:
    """Generate scene ``seed`` with ``num_views`` views of ``size`` = (W, H) into ``out_dir``
    (see the module docstring for the layout); returns ``out_dir``. The images, cam files and
    depth maps of a scene already there are deleted first."""
    out = Path(out_dir)
    clock = time.perf_counter()
    scene = make_scene(num_views, size, seed, config)
    world_s = time.perf_counter() - clock
    config, world, cameras = scene.config, scene.world, scene.cameras
    for sub, pattern in SCENE_FILES:  # a previous, larger scene must not leave views behind
        (out / sub).mkdir(parents=True, exist_ok=True)
        for stale in (out / sub).glob(pattern):
            stale.unlink()
    tie_rng = _streams(seed)[3]
    visibility = VisibilityIndex(cameras, config.tie_depth_tolerance)
    sampler = VoxelSampler(config.gt_voxel_gsd * scene.gsd_m, np.zeros(3), config.gt_max_points)
    tie_points = []
    fallback = (0.5 * scene.params.altitude_m, 2.0 * scene.params.altitude_m)
    log.info("synth: %d views %dx%d, %d buildings, %d trees, GSD %.3f m (world: %.1f s)",
             num_views, *size, world.num_buildings, world.num_trees, scene.gsd_m, world_s)
    clock = time.perf_counter()
    for i, cam in enumerate(cameras):
        view = render_view(world, cam, config.supersample, config.shadows)
        _write_view(out, f"{i:08d}", cam, view, config, fallback)
        pixels = np.flatnonzero(view.depth.ravel() > 0)
        points = backproject(view.depth, cam, pixels)
        colors = np.rint(view.clean_rgb.reshape(-1, 3)[pixels] * 255).astype(np.uint8)
        sampler.add(points, colors)
        visibility.add(i, view.depth, points)
        tie = sample_pixels(view.depth, config.tie_points_per_view, tie_rng)
        tie_points.append(backproject(view.depth, cam, tie))
        if (i + 1) % 100 == 0:
            log.info("synth: rendered %d / %d views", i + 1, num_views)

    log.info("synth: rendered and wrote %d views in %.1f s", num_views, time.perf_counter() - clock)
    clock = time.perf_counter()
    tie_world = np.concatenate(tie_points) if tie_points else np.zeros((0, 3))
    point_idx, view_idx = visibility.observations(tie_world)
    centers = np.stack([c.center_world for c in cameras])
    neighbors = select_views(tie_world, point_idx, view_idx, centers, config.num_neighbors)
    write_pair_file(out / "cams" / "pair.txt", dict(enumerate(neighbors)))
    log.info("synth: view selection from %d tie points (%d observations) in %.1f s",
             len(tie_world), len(point_idx), time.perf_counter() - clock)

    gt_points, gt_colors = sampler.result()
    cloud = o3d.t.geometry.PointCloud()
    cloud.point.positions = o3d.core.Tensor(gt_points)
    cloud.point.colors = o3d.core.Tensor(gt_colors)
    with atomic_path(out / GT_POINTS_FILE) as tmp:  # .ply kept: Open3D picks the format from it
        if not o3d.t.io.write_point_cloud(str(tmp), cloud):
            raise ValueError(f"{out / GT_POINTS_FILE}: cannot write the point cloud")

    meta = _metadata(scene, size, sampler.voxel_m, gt_points, len(tie_world), len(point_idx))
    write_text_atomic(out / META_FILE, json.dumps(meta, indent=1))
    log.info("synth: wrote %s (%d GT points)", out, len(gt_points))
    return out


def _write_view(out: Path, name: str, cam: Camera, view: RenderedView, config: SynthConfig,
                fallback: tuple[float, float]) -> None:
    """Image, depth map and cam file (with the view's depth range) of one view."""
    write_image(out / "blended_images" / f"{name}.jpg", view.image, config.jpeg_quality)
    write_pfm(out / "rendered_depth_maps" / f"{name}.pfm", view.depth)
    lo, hi = depth_range(view.depth, config.depth_range_percentiles, config.depth_range_margin,
                         fallback)
    write_cam_file(out / "cams" / f"{name}_cam.txt", cam.cam_from_world, cam.K, lo, hi,
                   config.depth_num)


def _metadata(scene: SynthScene, size, voxel_m: float, gt_points: np.ndarray, num_tie: int,
              num_obs: int) -> dict:
    world, cams = scene.world, scene.cameras
    lo = gt_points.min(axis=0).tolist() if len(gt_points) else None
    hi = gt_points.max(axis=0).tolist() if len(gt_points) else None
    return {
        "format_version": FORMAT_VERSION,
        "generator": "pipeline.synth",
        "seed": scene.seed,
        "num_views": len(cams),
        "num_oblique": sum(c.kind == "oblique" for c in cams),
        "image_size": list(size),
        "units": "m",
        "gsd_m": scene.gsd_m,
        "gsd_definition": "altitude_m / focal_px: metres per pixel at nadir on z = 0",
        "focal_px": float(cams[0].K[0, 0]),
        "altitude_m": scene.params.altitude_m,
        "horizontal_fov_deg": scene.params.horizontal_fov_deg,
        "gt_voxel_m": voxel_m,
        "gt_points": len(gt_points),
        "gt_bounds_min": lo,
        "gt_bounds_max": hi,
        "world_bounds_xy": world.bounds_xy.tolist(),
        "num_buildings": world.num_buildings,
        "num_trees": world.num_trees,
        "num_tie_points": num_tie,
        "num_tie_observations": num_obs,
        "sun_dir": world.sun_dir.tolist(),
        "views": [{"id": i, "kind": c.kind, "gain": c.gain, "white_balance": list(c.white_balance)}
                  for i, c in enumerate(cams)],
        "config": to_dict(scene.config),
        "params": to_dict(scene.params),
    }
