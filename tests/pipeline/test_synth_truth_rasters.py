"""Ground-truth orthophoto and DSM of synthetic scenes: heights agree with the written depth
maps, colours with the renderer's clean colours, and the world is rebuilt from the metadata."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.io.pfm import read_pfm
from pipeline.synth import SynthConfig, make_scene, synthesize_scene
from pipeline.synth.materials import LABEL
from pipeline.synth.observe import backproject
from pipeline.synth.render import render_view
from pipeline.synth.truth_rasters import (grid_cell_m, scene_world, truth_rasters,
                                           truth_rasters_for_scene)

SIZE, NUM_VIEWS, SEED = (96, 72), 6, 3
# A small built-up scene: buildings and trees in view, small texture tiles for speed.
TOWN = SynthConfig(texture_tile_px=256, building_occupancy=(0.6, 0.9), urban_share=(0.7, 1.0),
                   tree_density_per_ha=(30.0, 60.0))
SAME_SURFACE_M = 1e-3


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    return synthesize_scene(tmp_path_factory.mktemp("town"), NUM_VIEWS, SIZE, SEED, TOWN)


@pytest.fixture(scope="module")
def scene():
    return make_scene(NUM_VIEWS, SIZE, SEED, TOWN)


def test_heights_are_the_top_surface_the_written_depth_maps_see(town, scene):
    seen = []
    for i, cam in enumerate(scene.cameras):
        if cam.kind == "nadir":
            depth = read_pfm(town / "rendered_depth_maps" / f"{i:08d}.pfm")
            labels = render_view(scene.world, cam, supersample=1, shadows=False)
            np.testing.assert_array_equal(labels.depth, depth)  # the written map is this view's
            points = backproject(depth, cam, np.arange(depth.size))
            seen.append(points[(depth.ravel() > 0) & (labels.labels.ravel() != LABEL["wall"])])
    seen = np.concatenate(seen)
    _, height, valid = truth_rasters_for_scene(town, seen[None, :, :2], scene.gsd_m)
    assert valid.all()
    diff = height[0] - seen[:, 2]
    # The top surface is never below a surface point the cameras see (walls left out: a
    # vertical ray through a point on a wall grazes it) ...
    assert diff.min() > -SAME_SURFACE_M, diff.min()
    # ... and is that point, except where a crown or an eave overhangs what a camera sees.
    same = np.abs(diff) < SAME_SURFACE_M
    assert len(seen) > 20000 and same.mean() > 0.94, (len(seen), same.mean())


def test_colours_are_the_renderers_clean_colours(scene):
    rng = np.random.default_rng(0)
    errors = []
    for cam in scene.cameras[:2]:
        view = render_view(scene.world, cam, supersample=1, shadows=True)
        H, W = view.depth.shape
        ys, xs = np.divmod(np.arange(H * W), W)
        central = np.hypot(xs - cam.K[0, 2], ys - cam.K[1, 2]) < 20  # near-vertical rays
        pixels = rng.choice(np.flatnonzero(central & (view.depth.ravel() > 0)), 150, False)
        points = backproject(view.depth, cam, pixels)
        rays = cam.pixel_rays_world(xs[pixels], ys[pixels])
        footprint = view.depth.ravel()[pixels] * np.linalg.norm(rays, axis=1) / cam.K[0, 0]
        clean = np.rint(view.clean_rgb.reshape(-1, 3)[pixels] * 255)
        for point, fp, expected in zip(points, footprint, clean):
            rgb, height, _ = truth_rasters(scene.world, point[None, None, :2], float(fp), 1)
            if abs(height[0, 0] - point[2]) < SAME_SURFACE_M:  # the same surface point
                errors.append(np.abs(rgb[0, 0] - expected).max())
    errors = np.array(errors)
    assert len(errors) > 250 and np.median(errors) <= 1 and np.quantile(errors, 0.99) <= 3, \
        np.quantile(errors, [0.5, 0.99, 1.0])


def test_rasters_have_the_grid_shape_and_invalid_cells_outside_the_world(scene):
    x0, y0, x1, y1 = scene.world.bounds_xy
    xs = np.linspace(0.5 * (x0 + x1) - 30, 0.5 * (x0 + x1) + 30, 13)
    ys = np.linspace(0.5 * (y0 + y1) + 20, 0.5 * (y0 + y1) - 20, 9)
    xy = np.stack(np.meshgrid(xs, ys), -1)
    xy[0, 0] = (x1 + 1000.0, y1 + 1000.0)  # outside the modelled area
    assert grid_cell_m(xy) == pytest.approx(5.0)
    rgb, height, valid = truth_rasters(scene.world, xy, supersample=2)  # cell_m from the grid
    assert rgb.shape == (9, 13, 3) and rgb.dtype == np.uint8
    assert height.shape == valid.shape == (9, 13) and height.dtype == np.float64
    assert not valid[0, 0] and np.isnan(height[0, 0]) and (rgb[0, 0] == 0).all()
    assert valid.sum() == valid.size - 1 and (rgb[valid].max(axis=1) > 0).all()
    _, height_1, _ = truth_rasters(scene.world, xy, 5.0, supersample=1)
    np.testing.assert_array_equal(height_1, height)  # heights come from the centre ray


def test_scene_metadata_and_input_errors_are_reported(town, scene, tmp_path):
    with pytest.raises(FileNotFoundError, match="synth_meta.json"):
        scene_world(tmp_path)
    meta = json.loads((town / "synth_meta.json").read_text())
    meta["num_buildings"] += 1
    (tmp_path / "synth_meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="num_buildings"):
        scene_world(tmp_path)
    with pytest.raises(ValueError, match="xy must be"):
        truth_rasters(scene.world, np.zeros((4, 2)), 1.0)
    with pytest.raises(ValueError, match="cell_m"):
        truth_rasters(scene.world, np.zeros((1, 4, 2)), 0.0)
    with pytest.raises(ValueError, match="pass cell_m"):
        truth_rasters(scene.world, np.zeros((1, 1, 2)))
