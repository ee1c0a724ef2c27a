"""Synthetic scene generator: determinism, CLI, config, textures, flight plan, in-memory API."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from configs.loader import ConfigError, load_yaml
from pipeline.cli import main
from pipeline.io.pfm import read_pfm
from pipeline.synth import SynthConfig, make_scene, render_views, synthesize_scene
from pipeline.synth.config import SceneParams, sample_scene_params
from pipeline.synth.flight import look_pose, plan_flight
from pipeline.synth.observe import VoxelSampler
from pipeline.synth.textures import MipTexture, box_filtered_pulse

SIZE = (64, 48)
TINY = SynthConfig(texture_tile_px=128)
PER_OBJECT_RANGES = ("building_height_m", "roof_pitch_deg", "tree_height_m")


def scene_files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files_and_another_seed_another_scene(tmp_path):
    a = scene_files(synthesize_scene(tmp_path / "a", 4, SIZE, 11, TINY))
    b = scene_files(synthesize_scene(tmp_path / "b", 4, SIZE, 11, TINY))
    c = scene_files(synthesize_scene(tmp_path / "c", 4, SIZE, 12, TINY))
    assert len(a) == 4 * 3 + 3 and a == b
    assert set(a) == set(c)
    differing = [k for k in a if a[k] != c[k]]
    assert len(differing) == len(a)  # every image, depth map, cam file and the rest


def test_in_memory_rendering_matches_the_written_depth(tmp_path):
    root = synthesize_scene(tmp_path / "s", 3, SIZE, 4, TINY)
    scene = make_scene(3, SIZE, 4, TINY)
    views = render_views(scene.world, scene.cameras)
    assert views.images.shape == (3, SIZE[1], SIZE[0], 3) and views.images.dtype == np.uint8
    assert views.depths.shape == (3, SIZE[1], SIZE[0]) and views.depths.dtype == np.float32
    for i in range(3):
        np.testing.assert_array_equal(views.depths[i], read_pfm(root / "rendered_depth_maps" /
                                                                f"{i:08d}.pfm"))


def test_cli_writes_a_scene_and_refuses_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "cli"
    argv = ["synth", str(out), "--views", "3", "--size", "64x48", "--seed", "2",
            "--set", "texture_tile_px=64"]
    assert main(argv) == 0
    assert len(list((out / "blended_images").glob("*.jpg"))) == 3
    assert (out / "cams" / "pair.txt").is_file() and (out / "gt_points.ply").is_file()
    assert main(argv) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(argv[:3] + ["2"] + argv[4:] + ["--overwrite"]) == 0
    assert len(list((out / "blended_images").glob("*.jpg"))) == 2  # no stale third view
    assert len(list((out / "cams").glob("*_cam.txt"))) == 2
    assert main(["synth", str(tmp_path / "x"), "--set", "no_such_key=1"]) == 2


def test_default_yaml_matches_the_dataclass_and_bad_configs_are_errors(tmp_path):
    from configs import preset_path
    assert load_yaml(SynthConfig, preset_path("synth_default")) == SynthConfig()
    bad = tmp_path / "bad.yaml"
    bad.write_text("altitude_m: [80, 120]\naltitude_max: 3\n")
    with pytest.raises(ConfigError, match="altitude_max"):
        load_yaml(SynthConfig, bad)
    with pytest.raises(ConfigError, match="altitude_m"):
        SynthConfig(altitude_m=(120.0, 80.0))
    with pytest.raises(ConfigError, match="horizon"):
        SynthConfig(oblique_tilt_deg=(50.0, 60.0))


def test_scene_parameters_come_from_the_seed_within_the_ranges():
    config = SynthConfig(altitude_m=(90.0, 90.0))
    draws = [sample_scene_params(config, np.random.default_rng(s)) for s in range(30)]
    assert all(p.altitude_m == 90.0 for p in draws)
    for f in dataclasses.fields(SceneParams):
        if f.name == "flight_heading_deg":
            continue
        lo, hi = getattr(config, f.name)
        drawn = [getattr(p, f.name) for p in draws]
        if f.name in PER_OBJECT_RANGES:  # kept as ranges: each object draws its own
            assert all(d == (lo, hi) for d in drawn), f.name
            continue
        assert all(lo <= d <= hi for d in drawn), f.name
        if hi > lo:
            assert np.ptp(drawn) > 0.3 * (hi - lo), f.name
    assert sample_scene_params(config, np.random.default_rng(7)) == \
        sample_scene_params(config, np.random.default_rng(7))


def test_mip_texture_is_periodic_exact_at_texel_centres_and_averages_when_far():
    rng = np.random.default_rng(0)
    tile = rng.uniform(0, 1, (16, 16, 3)).astype(np.float32)
    tex = MipTexture.from_tile(tile, texel_m=0.5)
    assert tex.period_m == 8.0
    i, j = rng.integers(0, 16, 50), rng.integers(0, 16, 50)
    u, v = (j + 0.5) * 0.5, (i + 0.5) * 0.5
    fine = np.full(50, 1e-3)
    np.testing.assert_allclose(tex.sample(u, v, fine), tile[i, j], atol=1e-6)
    np.testing.assert_allclose(tex.sample(u + 8.0, v - 16.0, fine), tile[i, j], atol=1e-5)
    far = tex.sample(u, v, np.full(50, 100.0))
    mean = np.broadcast_to(tile.reshape(-1, 3).mean(0), far.shape)
    np.testing.assert_allclose(far, mean, atol=1e-5)
    # One level up (footprint = 2 texels) at a 2x2 block centre: the block's average.
    block = tex.sample(np.array([0.5]), np.array([0.5]), np.array([1.0]))
    np.testing.assert_allclose(block[0], tile[:2, :2].reshape(-1, 3).mean(0), atol=1e-5)


def test_box_filtered_pulse_is_the_pulse_when_sharp_and_its_duty_when_wide():
    x = np.array([0.1, 0.25, 0.5, 0.9, 1.1])
    sharp = box_filtered_pulse(x, 1.0, 0.3, np.full(5, 1e-6))
    np.testing.assert_allclose(sharp, [1, 1, 0, 0, 1], atol=1e-4)
    np.testing.assert_allclose(box_filtered_pulse(x, 1.0, 0.3, np.full(5, 1.0)), 0.3, atol=1e-9)
    np.testing.assert_allclose(box_filtered_pulse(np.array([0.3]), 1.0, 0.3, np.array([0.2])), 0.5)


def test_nadir_pose_puts_the_flight_direction_up_and_its_right_on_the_right():
    heading = np.radians(30.0)
    pose = look_pose(np.array([10.0, 5.0, 100.0]), 0.0, heading)
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    ahead = np.array([10 + 20 * np.cos(heading), 5 + 20 * np.sin(heading), 0.0])
    right = np.array([10 + 20 * np.sin(heading), 5 - 20 * np.cos(heading), 0.0])

    def project(p):
        q = pose[:3, :3] @ p + pose[:3, 3]
        return (K @ q)[:2] / q[2], q[2]

    (x, y), z = project(ahead)
    assert z == pytest.approx(100.0) and x == pytest.approx(49.5) and y < 39.5 - 10
    (x, y), _ = project(right)
    assert x > 49.5 + 10 and y == pytest.approx(39.5)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    oblique = look_pose(np.zeros(3), np.radians(35.0), heading)
    optical_axis = oblique[2, :3]  # camera z in world coordinates
    assert np.degrees(np.arccos(-optical_axis[2])) == pytest.approx(35.0)


def test_nadir_lines_have_the_drawn_overlaps_and_obliques_the_drawn_share():
    config = SynthConfig(attitude_jitter_deg=(0, 0), position_jitter_m=(0, 0),
                         altitude_jitter=(0, 0))
    params = sample_scene_params(config, np.random.default_rng(3))
    cams = plan_flight(params, 60, (120, 90), np.random.default_rng(3))
    nadir = [c for c in cams if c.kind == "nadir"]
    assert len(cams) - len(nadir) == round(60 * params.oblique_share)
    f = cams[0].K[0, 0]
    shot = params.altitude_m * 90 / f * (1 - params.forward_overlap)
    line = params.altitude_m * 120 / f * (1 - params.side_overlap)
    centers = np.array([c.center_world for c in nadir])
    steps = np.linalg.norm(np.diff(centers[:, :2], axis=0), axis=1)
    assert np.isclose(steps, shot).sum() >= 0.7 * len(steps)
    jumps = steps[~np.isclose(steps, shot)]
    np.testing.assert_allclose(jumps, line, rtol=1e-9)
    assert np.allclose(centers[:, 2], params.altitude_m)


def test_voxel_sampler_keeps_the_first_point_per_voxel_and_coarsens_to_fit():
    points = np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.3], [1.5, 0.5, 0.5], [3.2, 0.1, 0.1]])
    colors = np.arange(12, dtype=np.uint8).reshape(4, 3)
    sampler = VoxelSampler(1.0, np.zeros(3), max_points=10, merge_every=2)
    sampler.add(points[:2], colors[:2])
    sampler.add(points[2:], colors[2:])
    kept, kept_colors = sampler.result()
    np.testing.assert_array_equal(kept, points[[0, 2, 3]].astype(np.float32))
    np.testing.assert_array_equal(kept_colors, colors[[0, 2, 3]])
    small = VoxelSampler(1.0, np.zeros(3), max_points=2)
    small.add(points, colors)
    kept, _ = small.result()
    assert small.voxel_m == 2.0 and len(kept) == 2  # voxels [0, 2) and [2, 4) along x
