"""``scene.max_size_px: auto`` (the default) through the config, ``d2hc info`` and the start of
``d2hc run``: drone-sized photos are read at 768 px and the log says so; small scenes keep the
fingerprints they had with null; bad values are one line naming the field."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import yaml

from configs.loader import ConfigError
from pipeline.cli import main
from pipeline.config import load_run_config
from pipeline.runner.driver import prepare_run
from pipeline.store import RunStore
from pipeline.stages.registry import REGISTRY
from run_helpers import run_config

PHOTO_SIZE = (1600, 1200)


@pytest.fixture
def photo_scene(tmp_path):
    """Three 1600x1200 views in the MVSNet layout, cameras 1 m apart looking down +z."""
    root = tmp_path / "photos"
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    w, h = PHOTO_SIZE
    image = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    for i, (x, y) in enumerate([(0, 0), (1, 0), (0, 1)]):
        cv2.imwrite(str(root / "images" / f"{i:08d}.jpg"), image)
        (root / "cams" / f"{i:08d}_cam.txt").write_text(
            f"extrinsic\n1 0 0 {-x}\n0 1 0 {-y}\n0 0 1 0\n0 0 0 1\n\n"
            f"intrinsic\n{w} 0 {(w - 1) / 2}\n0 {w} {(h - 1) / 2}\n0 0 1\n\n20 0.5 64 40\n")
    (root / "pair.txt").write_text("3\n0\n2 1 3.0 2 2.0\n1\n2 0 3.0 2 1.0\n2\n2 0 2.0 1 1.0\n")
    return root


def _prepared(scene, out, *overrides):
    run = prepare_run(scene, out, run_config(*overrides))
    return run, yaml.safe_load((out / "config.yaml").read_text())


def test_run_reads_photos_at_768_px_and_says_so(photo_scene, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="d2hc.run")
    run, written = _prepared(photo_scene, tmp_path / "auto")
    assert {(v.width, v.height) for v in run.scene.views} == {(768, 576)}
    assert RunStore.open(tmp_path / "auto", REGISTRY).shape == (3, 576, 768)
    assert written["scene"]["max_size_px"] == 768 == run.ctx.config.scene.max_size_px
    messages = [r.getMessage() for r in caplog.records if r.name == "d2hc.run"]
    assert ("scene.max_size_px auto: 1600x1200 photos resized to 768x576 (set "
            "scene.max_size_px to choose)") in messages
    estimate = next(m for m in messages if m.startswith("estimate:"))
    assert "per view" in estimate and "GB" in estimate and "768x576" in estimate
    explicit, _ = _prepared(photo_scene, tmp_path / "explicit", "scene.max_size_px=768")
    assert (RunStore.open(tmp_path / "auto", REGISTRY).recorded_fingerprints()
            == RunStore.open(tmp_path / "explicit", REGISTRY).recorded_fingerprints())
    full, _ = _prepared(photo_scene, tmp_path / "full", "scene.max_size_px=null")
    assert {(v.width, v.height) for v in full.scene.views} == {PHOTO_SIZE}
    smaller, _ = _prepared(photo_scene, tmp_path / "smaller", "scene.max_size_px=400")
    assert {(v.width, v.height) for v in smaller.scene.views} == {(400, 300)}


def test_small_scenes_keep_their_fingerprints(run_scene, tmp_path):
    auto, written = _prepared(run_scene[0], tmp_path / "auto")
    null, _ = _prepared(run_scene[0], tmp_path / "null", "scene.max_size_px=null")
    assert {(v.width, v.height) for v in auto.scene.views} == {(128, 96)}
    assert written["scene"]["max_size_px"] is None
    assert (RunStore.open(tmp_path / "auto", REGISTRY).recorded_fingerprints()
            == RunStore.open(tmp_path / "null", REGISTRY).recorded_fingerprints())


def test_info_prints_the_size_chosen_and_an_estimate(photo_scene, capsys):
    assert main(["info", str(photo_scene), "--set", "model.estimator=planesweep"]) == 0
    out = capsys.readouterr().out
    assert "size:    768x576 (resized/cropped from 1600x1200): 3 view(s)" in out
    assert "scene.max_size_px auto: 1600x1200 photos resized to 768x576" in out
    estimate = next(line for line in out.splitlines() if line.startswith("estimate:"))
    assert "planesweep" in estimate and "768x576" in estimate and "D=128" in estimate
    assert main(["info", str(photo_scene), "--max-size", "400", "--set",
                 "model.estimator=planesweep"]) == 0
    out = capsys.readouterr().out
    assert "size:    400x300" in out and "scene.max_size_px auto" not in out


@pytest.mark.parametrize("value, expected", [
    ("big", "overrides.scene.max_size_px: expected an integer or 'auto' or null, got 'big'"),
    ("2.5", "overrides.scene.max_size_px: expected an integer or 'auto' or null, got 2.5"),
    ("0", "scene.max_size_px: expected 'auto', null or an integer >= scene.size_multiple (4), "
          "got 0")])
def test_bad_values_are_one_line_naming_the_field(value, expected, photo_scene, tmp_path,
                                                  capsys):
    with pytest.raises(ValueError) as error:
        load_run_config(None, [f"scene.max_size_px={value}"])
    assert str(error.value) == expected
    assert isinstance(error.value, ConfigError) == (value != "0")
    for argv in (["info", str(photo_scene)], ["run", str(photo_scene), str(tmp_path / "out")]):
        assert main([*argv, "--set", f"scene.max_size_px={value}"]) == 2
        assert capsys.readouterr().err == f"d2hc {argv[0]}: error: {expected}\n"
    assert not (tmp_path / "out").exists()
