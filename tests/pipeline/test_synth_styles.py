"""Survey styles (configs/synth_styles): each renders, and each differs from the defaults in the
statistic it claims (contrast, texture spectrum, crop cover, relief, buildings, trees, flight)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from configs.loader import ConfigError
from pipeline.cli import main
from pipeline.synth import make_scene, render_view, render_views
from pipeline.synth.config import SynthConfig, load_style, style_names, style_roles
from pipeline.synth.materials import GRASS, LABEL

SIZE = (64, 48)
SEED = 31


def tiny(style: str) -> SynthConfig:
    return dataclasses.replace(load_style(style), texture_tile_px=128, supersample=1)


def world_of(style: str, views: int = 6):
    return make_scene(views, SIZE, SEED, tiny(style))


def test_every_style_has_one_role_and_at_least_five_exist():
    roles = style_roles()
    assert len(style_names()) >= 5
    assert roles["tuning"] and roles["held_out"]
    assert not set(roles["tuning"]) & set(roles["held_out"])
    assert sorted(roles["tuning"] + roles["held_out"]) == style_names()


def test_unknown_style_is_refused_with_the_known_ones():
    with pytest.raises(ConfigError, match="low_contrast"):
        load_style("no_such_style")


@pytest.mark.parametrize("style", style_names())
def test_each_style_renders_and_changes_the_config(style):
    assert tiny(style) != tiny("default")
    scene = make_scene(3, SIZE, SEED, tiny(style))
    views = render_views(scene.world, scene.cameras[:2], supersample=1)
    assert np.isfinite(views.depths).all() and (views.depths > 0).mean() > 0.9
    assert views.images.std() > 1.0   # not a blank image


def luminance_contrast(style: str) -> float:
    """Mean absolute difference of neighbouring ground pixels over their mean level (texture
    contrast; building edges left out), noise-free images of 3 views."""
    scene, found = world_of(style, 3), []
    for cam in scene.cameras[:3]:
        view = render_view(scene.world, cam, 1)
        gray = view.clean_rgb.mean(axis=-1).astype(np.float64)
        ground = view.labels == LABEL["ground"]
        pairs = ground[:, 1:] & ground[:, :-1]
        found.append(np.abs(np.diff(gray, axis=-1))[pairs].mean() / gray[ground].mean())
    return float(np.mean(found))


def test_low_contrast_images_have_less_local_contrast():
    assert luminance_contrast("low_contrast") < 0.6 * luminance_contrast("default")


def coarse_log_std(style: str) -> float:
    """Std of log albedo of the grass tile averaged over 16x16 texels (texture's large scales)."""
    level = world_of(style, 3).world.materials.textures[GRASS].levels[4][:-1, :-1]
    return float(np.log(level.mean(axis=-1)).std())


def test_photographic_textures_carry_more_large_scale_variation():
    assert coarse_log_std("photographic") > 2.0 * coarse_log_std("default")


def test_repetitive_fields_cover_most_ground_with_crop_rows():
    crop = {s: float(world_of(s).world.ground_map.values[..., 1].mean())
            for s in ("default", "repetitive_fields")}
    assert crop["repetitive_fields"] > 0.5 > 0.3 > crop["default"]


def test_mountain_terrain_is_steeper_with_at_least_the_default_relief():
    def relief(style):
        terrain = world_of(style).world.terrain
        gy, gx = np.gradient(terrain.heights, terrain.cell_m)
        return float(np.hypot(gx, gy).mean()), float(terrain.heights.std())
    (slope, std), (base_slope, base_std) = relief("mountain"), relief("default")
    assert slope > 1.5 * base_slope and std > base_std


def built_height(style: str) -> tuple[int, float]:
    world = world_of(style).world
    area_ha = float(np.prod(world.bounds_xy[2:] - world.bounds_xy[:2])) / 1e4
    return world.num_buildings / area_ha, world.top_z - float(world.terrain.heights.max())


def test_dense_highrise_has_more_and_taller_buildings():
    (density, top), (base_density, base_top) = built_height("dense_highrise"), built_height("default")
    assert density > 1.5 * base_density and top > 30.0 > base_top


def test_forest_has_several_times_the_trees():
    def per_ha(style):
        world = world_of(style).world
        return world.num_trees / (float(np.prod(world.bounds_xy[2:] - world.bounds_xy[:2])) / 1e4)
    assert per_ha("forest") > 3 * per_ha("default")


def test_low_oblique_flies_lower_with_more_tilted_views():
    def flight(style):
        scene = world_of(style, 12)
        tilt = [np.degrees(np.arccos(-c.cam_from_world[2, 2])) for c in scene.cameras]
        return scene.params.altitude_m, float(np.mean(np.array(tilt) > 30.0))
    (alt, oblique), (base_alt, base_oblique) = flight("low_oblique"), flight("default")
    assert alt < 0.75 * base_alt and oblique >= base_oblique + 0.2


def test_synth_cli_writes_a_style(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(["synth", str(out), "--views", "2", "--size", "32x24", "--seed", "3",
                 "--style", "low_contrast", "--set", "texture_tile_px=64"]) == 0
    assert (out / "synth_meta.json").is_file()
