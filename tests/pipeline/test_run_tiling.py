"""The tile, fuse and merge stages: a tiled run fuses exactly the points of an untiled one (no
point lost or duplicated at tile borders), with and without voxel averaging, and the merged PLY
has the same bytes whatever the tiling and however many workers ran it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.io.ply import read_ply
from pipeline.io.ply_merge import read_ply_header
from pipeline.run_folder import read_tile_plan, tile_path
from pipeline.runner import prepare_run, run_pipeline
from pipeline.stages.tile import FilteredViews, make_tile_plan
from run_helpers import run_config

SYNC = "cluster.scheduler_address=synchronous"


@pytest.fixture()
def retiled_copy(reference_run, tmp_path):
    """A copy of the reference run and a function re-running its tile stage with settings."""
    out = tmp_path / "out"
    shutil.copytree(reference_run[0], out)
    scene = json.loads((out / "run.json").read_text())["scene"]

    def retile(*settings):
        summary = run_pipeline(scene, out, run_config(SYNC, *settings), restart_from="tile")
        assert summary.complete
        return summary, read_ply(out / "merged.ply")
    return out, retile


def test_tiled_fusion_equals_untiled(reference_run, retiled_copy):
    reference, ref_summary = reference_run
    out, retile = retiled_copy
    assert ref_summary.num_tiles == 1          # default target: the whole scene in one tile
    untiled = read_ply(reference / "merged.ply")
    summary, tiled = retile("tile.tile_size_m=40")
    plan = read_tile_plan(out)
    counts = [read_ply_header(tile_path(out, t.id)).count for t in plan.tiles]
    assert summary.num_tiles == len(plan.tiles) >= 4 and sum(c > 0 for c in counts) >= 4
    assert sum(counts) == len(tiled) == len(untiled)
    assert (out / "merged.ply").read_bytes() == (reference / "merged.ply").read_bytes()
    assert len(np.unique(tiled.points, axis=0)) == len(tiled)   # nothing twice at the borders
    # each tile holds exactly the points of its core
    for entry, count in zip(plan.tiles, counts):
        if count:
            points = read_ply(tile_path(out, entry.id)).points
            assert (plan.grid.tile_of_points(points) == entry.index).all()


def test_tiled_voxel_averaging_equals_untiled(reference_run, retiled_copy, run_scene):
    out, retile = retiled_copy
    voxel = 2 * run_scene[1]["gsd_m"]
    one_summary, one_tile = retile(f"fuse.voxel_size_m={voxel}")
    assert one_summary.num_tiles == 1
    one_tile_bytes = (out / "merged.ply").read_bytes()
    summary, tiled = retile(f"fuse.voxel_size_m={voxel}", "tile.tile_size_m=30")
    assert summary.num_tiles >= 4
    assert 0 < len(tiled) < 0.8 * reference_run[1].num_points   # voxels merge points
    assert (out / "merged.ply").read_bytes() == one_tile_bytes
    frame = read_tile_plan(out).grid.frame
    cells = np.floor(frame.to_ground(tiled.points) / voxel)
    assert len(np.unique(cells, axis=0)) == len(tiled)        # one point per voxel


def test_the_tile_plan_from_the_filter_reports_is_the_one_the_store_gives(reference_run,
                                                                          retiled_copy):
    """The reference run planned its tiles from what its filter tasks reported (bounds, counts,
    median depths for the DSM's cell); read back from the store, wholly or for half the views
    (a resumed run's mix; a view reported twice keeps its last report), they give the same
    plan."""
    out, _ = retiled_copy
    run = prepare_run(json.loads((out / "run.json").read_text())["scene"], out, run_config())
    reported = read_tile_plan(reference_run[0])
    assert reported.raster is not None and reported.gsd_m > 0   # the DSM's median depths used
    store = run.store
    half = store.done_keys("filter")[1::2]
    known = [(v, *store.read("ground_bounds", v).tolist(), int(store.read("num_points", v)),
              store.done_record("filter", v)["median_depth"] or float("nan")) for v in half]
    stale = [(v, *(10 * np.asarray(row[1:5])).tolist(), 1, 1.0) for v, *row in known]
    for filtered in (None, FilteredViews.of(known), FilteredViews.of(stale + known)):
        assert make_tile_plan(run.ctx, store, filtered).to_dict() == reported.to_dict()


def test_tile_size_from_target_points(retiled_copy):
    out, retile = retiled_copy
    summary, cloud = retile("tile.target_points_per_tile=4000")
    plan = read_tile_plan(out)
    assert len(plan.tiles) >= 3
    assert plan.num_points == len(cloud)
    # tiles stay near the target (the estimate assumes evenly spread points)
    sizes = [read_ply_header(tile_path(out, t.id)).count for t in plan.tiles]
    assert max(sizes) <= 4 * 4000


@pytest.mark.parametrize("workers", [1, pytest.param(3, marks=pytest.mark.slow)])  # 3 on 2 cores
def test_the_merged_cloud_has_the_same_bytes_for_any_number_of_workers(workers, run_scene,
                                                                       reference_run, tmp_path):
    """The reference ran on 2 workers in one tile; this runs on ``workers`` in small tiles."""
    out = tmp_path / "out"
    summary = run_pipeline(run_scene[0], out, run_config(f"cluster.n_workers={workers}",
                                                         "tile.tile_size_m=40"))
    assert summary.complete and summary.num_tiles >= 4
    assert (out / "merged.ply").read_bytes() == (reference_run[0] / "merged.ply").read_bytes()
