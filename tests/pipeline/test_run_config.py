"""The run config: the preset holds every default, stage fingerprints follow their sections,
and the ``d2hc run`` flags map onto the cluster section."""

from __future__ import annotations

import argparse

import pytest

from configs import preset_path
from configs.loader import ConfigError
from pipeline.cluster_sizing import local_sizing
from pipeline.commands.run import cluster_overrides, parse_adapt
from pipeline.config import RunConfig, load_run_config, stage_config
from pipeline.fingerprint import config_fingerprint
from pipeline.stages.registry import REGISTRY


def test_preset_holds_every_default_with_a_comment():
    assert load_run_config(str(preset_path("pipeline_default"))) == RunConfig()
    lines = [line.strip() for line in preset_path("pipeline_default").read_text().splitlines()]
    for i, line in enumerate(lines):
        if line and not line.startswith("#") and not line.endswith(":"):   # a leaf value
            assert lines[i - 1].startswith("#"), f"no comment above {line!r}"


def test_the_paper_filter_preset_restores_the_papers_check():
    filter_ = load_run_config(str(preset_path("filter_paper"))).filter
    assert (filter_.check, filter_.dynamic_lambda, filter_.dynamic_tau) == ("dynamic", 200.0, 1.8)
    assert filter_.dynamic_tau_scaling == "none" and filter_.dynamic_depth_steps is None
    assert load_run_config(str(preset_path("filter_paper"))).model == RunConfig().model


def test_stage_fingerprints_cover_their_sections_only():
    stages = [s for s in REGISTRY if s.config_fingerprint]
    assert {s.config_fingerprint for s in stages} == {
        n for n in REGISTRY.fingerprint_names if n.startswith("config/")}
    base = RunConfig()

    def prints(*overrides):
        config = load_run_config(None, list(overrides))
        return {s.config_fingerprint: config_fingerprint(stage_config(config, s)) for s in stages}

    ref = prints()
    changed = {o: {n for n, f in prints(o).items() if f != ref[n]} for o in (
        "filter.dynamic_tau=2.0", "ground.up_method=view_direction", "tile.halo_m=3",
        "fuse.voxel_size_m=0.5", "merge.file_name=x.ply", "model.depth.num_depths=64",
        "scene.max_size_px=640", "model.device=cpu", "model.torch_threads=3",
        "model.checkpoint=/elsewhere.pt", "cluster.n_workers=7", "model.planesweep.best_k=3")}
    assert changed == {
        "filter.dynamic_tau=2.0": {"config/filter"}, "ground.up_method=view_direction":
        {"config/filter"}, "tile.halo_m=3": {"config/tile"}, "fuse.voxel_size_m=0.5":
        {"config/fuse"}, "merge.file_name=x.ply": {"config/merge"},
        "model.depth.num_depths=64": {"config/infer"}, "scene.max_size_px=640": {"config/infer"},
        "model.device=cpu": set(), "model.torch_threads=3": set(),
        "model.checkpoint=/elsewhere.pt": set(), "cluster.n_workers=7": set(),
        "model.planesweep.best_k=3": set()}       # the network runs by default
    sweep = prints("model.estimator=planesweep")
    assert sweep["config/infer"] != prints("model.estimator=planesweep",
                                           "model.planesweep.best_k=3")["config/infer"]
    assert base.tile.tiling().target_points_per_tile == 2_000_000


def test_sections_validate_their_values():
    with pytest.raises(ValueError, match="num_neighbors"):
        load_run_config(None, ["filter.num_neighbors=0"])
    with pytest.raises(ValueError, match="adapt_min and cluster.adapt_max go together"):
        load_run_config(None, ["cluster.adapt_min=1"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_run_config(None, ["fuse.voxel=1"])
    with pytest.raises(ValueError, match="local_mean needs model.prob_radius >= 1"):
        load_run_config(None, ["model.prob_radius=0", "model.refinement=local_mean"])
    assert load_run_config(None, ["model.prob_radius=0"]).model.refinement == "parabola"
    with pytest.raises(ValueError, match=r"refinement: expected one of \[.none., .local_mean., .parabola.\]"):
        load_run_config(None, ["model.refinement=quadratic"])
    with pytest.raises(ValueError, match="prob_radius must be >= 0"):
        load_run_config(None, ["model.prob_radius=-1"])
    config = load_run_config(None, ["tile.tile_size_m=25", "filter.prob_thresh=0.2"])
    assert config.tile.tiling().tile_size_m == 25 and config.tile.tiling().target_points_per_tile is None
    assert config.filter.prob_thresh == 0.2


def test_cluster_flags_become_overrides():
    args = argparse.Namespace(workers=3, threads_per_worker=2, scheduler="tcp://h:8786",
                              adapt=parse_adapt("1:4"))
    config = load_run_config(None, cluster_overrides(args))
    c = config.cluster
    assert (c.n_workers, c.threads_per_worker, c.scheduler_address, c.adapt_min, c.adapt_max) == \
        (3, 2, "tcp://h:8786", 1, 4)
    with pytest.raises(argparse.ArgumentTypeError):
        parse_adapt("4:1")


def test_local_cluster_sizing_shares_out_the_cpus():
    default = RunConfig().cluster
    sizing = local_sizing(default, torch_threads=0, cpus=16, memory_bytes=64 << 30)
    assert (sizing.n_workers, sizing.threads_per_worker, sizing.torch_threads) == (16, 1, 1)
    small = local_sizing(default, torch_threads=0, cpus=16, memory_bytes=12 << 30)
    assert (small.n_workers, small.torch_threads) == (4, 4)      # memory-bound: 3 GB a worker
    explicit = local_sizing(load_run_config(None, ["cluster.n_workers=2"]).cluster, 0, cpus=2)
    assert (explicit.n_workers, explicit.torch_threads) == (2, 1)


def test_worker_setup_sets_torch_threads_from_the_task_slots(monkeypatch):
    import types

    import torch

    from pipeline.runner import cluster

    monkeypatch.setattr(cluster, "usable_cpus", lambda: 12)
    worker = types.SimpleNamespace(state=types.SimpleNamespace(nthreads=2))
    before = torch.get_num_threads()
    try:
        cluster.WorkerSetup(0, workers_per_host=3).setup(worker)
        assert torch.get_num_threads() == 2          # 12 CPUs / (2 threads x 3 workers)
        cluster.WorkerSetup(5).setup(worker)
        assert torch.get_num_threads() == 5          # model.torch_threads wins
    finally:
        torch.set_num_threads(before)
