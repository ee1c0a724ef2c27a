"""Training: a 2-step smoke run through the CLI, exact resume, and sample geometry."""

import json

import numpy as np
import pytest
import torch

from configs import preset_path
from configs.loader import apply_overrides, load_yaml
from pipeline.checkpoints import load_model, read_checkpoint
from pipeline.cli import main
from pipeline.scene.readers import read_scene
from pipeline.synth import synthesize_scene
from pipeline.training.config import TrainConfig
from pipeline.training.loop import train
from pipeline.training.samples import SampleSpec, SceneSamples, _source_window

TINY = [
    "synth.views_per_scene=6", "synth.sizes=[[96, 72]]", "synth.initial_scenes=1", "synth.num_scenes=1",
    "samples.crop_size=[48, 32]", "depth.num_depths=8", "batch_size=2", "steps_per_epoch=2",
    "validation.synth_seeds=[9100]", "validation.views_per_scene=5", "validation.sizes=[[96, 72]]",
    "validation.reference_views=1", "validation.depth.num_depths=8", "validation.num_source_views=2",
    "checkpoint_every_steps=1", "log_every_steps=1", "warmup_steps=1",
]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A folder whose run folders share one scene cache (``runs / "scene_cache"``: training
    renders its scenes beside its run folder), so each test does not render them again."""
    return tmp_path_factory.mktemp("training_runs")


def _tiny_config(*extra):
    config = load_yaml(TrainConfig, preset_path("train_aerial"))
    return apply_overrides(config, TINY + list(extra))


def test_two_step_training_smoke_run_writes_checkpoint_curve_and_usable_model(tmp_path, runs, capsys):
    args = ["train", "--config", str(preset_path("train_aerial")), "--out", str(runs / "smoke"),
            "--steps", "2"]
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    assert "trained to step 2" in capsys.readouterr().out
    assert (runs / "smoke" / "curve.png").stat().st_size > 0
    history = json.loads(read_checkpoint(runs / "smoke" / "last.pt")["extra"]["history"])
    assert len(history["train"]) == 2 and np.isfinite(history["train"][-1]["loss"])
    assert 0.0 <= history["val"][-1]["within_1pct"] <= 1.0
    net, meta = load_model(runs / "smoke" / "last.pt")
    assert meta["steps"] == 2 and net.regularizer.cost_skip is not None
    # export: the weights alone, as shipped, load into the same network
    shipped = tmp_path / "shipped.pt"
    assert main(["train", "--out", str(runs / "smoke"), "--export", str(shipped)]) == 0
    exported = read_checkpoint(shipped)
    assert "extra" not in exported and exported["metadata"]["steps"] == 2
    again, _ = load_model(shipped)
    for key, value in net.state_dict().items():
        assert torch.equal(value, again.state_dict()[key]), key
    assert shipped.stat().st_size < (runs / "smoke" / "last.pt").stat().st_size / 2


def test_resume_continues_exactly(runs):
    config = _tiny_config("precision=fp32", "steps=3", "steps_per_epoch=100")
    cache = runs / "scene_cache"
    train(config, runs / "resume_straight")
    train(config, runs / "resume_split", max_steps=2)
    (runs / "resume_split2").mkdir()
    (runs / "resume_split2" / "last.pt").write_bytes((runs / "resume_split" / "last.pt").read_bytes())
    train(config, runs / "resume_split2", resume=True)
    assert cache.is_dir()
    a = read_checkpoint(runs / "resume_straight" / "last.pt")
    b = read_checkpoint(runs / "resume_split2" / "last.pt")
    assert b["extra"]["step"] == 3
    for key, value in a["state_dict"].items():
        assert torch.allclose(value, b["state_dict"][key], atol=1e-6), key


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="last.pt"):
        train(_tiny_config(), tmp_path / "nothing", resume=True)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "scene"
    synthesize_scene(root, 6, size=(96, 72), seed=3)
    return read_scene(root)


def test_sample_shapes_and_ranges(scene):
    spec = SampleSpec(crop_size=(48, 32), num_views=3, photometric_jitter=0.0)
    s = SceneSamples(scene, spec).draw(np.random.default_rng(0))
    assert s.images.shape == (3, 3, 32, 48) and s.gt_depth.shape == (32, 48)
    valid = s.gt_depth[s.gt_depth > 0]
    assert valid.size and s.depth_min < valid.min() and valid.max() < s.depth_max


def test_source_window_contains_the_projected_crop_centre(scene):
    w, h = 48, 32
    ref = scene.views[0]
    depth = 0.5 * (ref.depth_min + ref.depth_max)
    checked = 0
    for x0, y0 in [(0, 0), (24, 20), (48, 40)]:
        centre = np.array([x0 + (w - 1) / 2, y0 + (h - 1) / 2, 1.0])
        world = ref.world_from_cam[:3, :3] @ (np.linalg.solve(ref.K, centre) * depth) + ref.world_from_cam[:3, 3]
        for j, _ in ref.neighbors[:3]:
            src = scene.views[j]
            p = src.K @ (src.cam_from_world[:3, :3] @ world + src.cam_from_world[:3, 3])
            u, v = p[:2] / p[2]
            if not (0 <= u <= src.width - 1 and 0 <= v <= src.height - 1):
                continue
            sx, sy = _source_window(ref, src, x0, y0, w, h, depth)
            assert 0 <= sx <= src.width - w and 0 <= sy <= src.height - h
            assert sx - 0.5 <= u <= sx + w - 0.5 and sy - 0.5 <= v <= sy + h - 0.5
            checked += 1
    assert checked >= 3


def test_validation_on_held_out_scene_folders_beside_synthetic_seeds(tmp_path, runs):
    """``validation.folders``: a BlendedMVS-layout folder with ground truth is validated at its
    own size, pooled with the synthetic seeds and reported on its own (``@folders``)."""
    held_out = synthesize_scene(tmp_path / "held_out", 5, size=(96, 72), seed=9200)
    config = _tiny_config("steps=1", "precision=fp32", f"validation.folders.roots=['{held_out}']")
    train(config, runs / "folders_run")
    val = json.loads(read_checkpoint(runs / "folders_run" / "last.pt")["extra"]["history"])["val"][-1]
    for key in ("within_1pct", "within_1pct@folders", "within_1pct@96x72"):
        assert 0.0 <= val[key] <= 1.0, val
    # folders only, no synthetic scene at all (a real-data run)
    config = _tiny_config("steps=1", "precision=fp32", "validation.synth_seeds=[]",
                          f"validation.folders.roots=['{held_out}']", f"folders.roots=['{held_out}']",
                          "synth=null")
    train(config, runs / "folders_only")
    val = json.loads(read_checkpoint(runs / "folders_only" / "last.pt")["extra"]["history"])
    assert 0.0 <= val["val"][-1]["within_1pct"] <= 1.0 and "within_1pct@folders" not in val


@pytest.mark.slow   # training robustness; the smoke run and exact resume stay in the default suite
def test_a_failing_validation_loses_no_steps(tmp_path, runs):
    """A held-out folder without ground truth: the error is logged and kept in the history, and
    the trained steps are saved; with no held-out scene at all validation is skipped."""
    held_out = synthesize_scene(tmp_path / "no_gt", 5, size=(96, 72), seed=9201)
    for path in (held_out / "rendered_depth_maps").iterdir():
        path.unlink()
    config = _tiny_config("validation.synth_seeds=[]", "steps=2", "precision=fp32",
                          f"validation.folders.roots=['{held_out}']")
    train(config, runs / "failing_run")
    state = read_checkpoint(runs / "failing_run" / "last.pt")
    assert state["extra"]["step"] == 2
    history = json.loads(state["extra"]["history"])
    assert "without ground-truth depth" in history["val"][-1]["error"]
    assert (runs / "failing_run" / "curve.png").is_file()
    train(_tiny_config("validation.synth_seeds=[]", "steps=1", "precision=fp32"),
          runs / "failing_none")
    history = json.loads(read_checkpoint(runs / "failing_none" / "last.pt")["extra"]["history"])
    assert history["val"][-1] == {"step": 1}


def test_narrow_pass_trains_from_the_shipped_weights_behind_the_frozen_coarse_sweep(runs):
    """configs/train_narrow.yaml at a tiny size: starts from the shipped weights (not random),
    the loss is the narrow pass's, and validation runs both passes."""
    from pipeline.checkpoints import DEFAULT_WEIGHTS

    config = apply_overrides(load_yaml(TrainConfig, preset_path("train_narrow")),
                             TINY + ["steps=1", "learning_rate=0.0", "narrow.coarse_depths=[8, 8]"])
    assert config.narrow is not None and config.init_checkpoint
    last = train(config, runs / "narrow")
    assert np.isfinite(last["loss"]) and 0.0 <= last["bin_accuracy"] <= 1.0
    history = json.loads(read_checkpoint(runs / "narrow" / "last.pt")["extra"]["history"])
    assert 0.0 <= history["val"][-1]["within_1pct"] <= 1.0
    trained, _ = load_model(runs / "narrow" / "last.pt")
    shipped, _ = load_model(DEFAULT_WEIGHTS)
    for key, value in shipped.state_dict().items():     # learning rate 0: still the start
        assert torch.equal(value, trained.state_dict()[key]), key
