"""The products of a run: the LAZ cloud, the DSM and orthophoto COGs and the report. The LAZ
holds the merged PLY's points in the products' frame; the rasters of a tiled run equal those of
an untiled one; the dsm stage resumes and restarts like the others."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io.geotiff import is_valid_cog, read_raster
from pipeline.io.las import read_las
from pipeline.io.ply import read_ply
from pipeline.product_eval import evaluate_dsm
from pipeline.scene.readers import read_scene
from pipeline.run_folder import read_tile_plan
from pipeline.runner import run_pipeline
from pipeline.store import RunStore
from pipeline.runner.true_depth import seed_true_depth
from pipeline.stages.registry import REGISTRY
from run_helpers import run_config
from tiling import ProductFrame

SYNC = "cluster.scheduler_address=synchronous"
PRODUCTS = ("merged.ply", "merged.laz", "dsm.tif", "dsm_hillshade.png", "ortho.tif", "ortho.png",
            "report.html", "tasks.jsonl")


def product_frame(out) -> ProductFrame:
    _, _, _, tags = read_raster(out / "dsm.tif")
    return ProductFrame.from_dict(json.loads(tags["D2HC_PRODUCT_FRAME"]))


def test_a_run_ends_in_laz_dsm_ortho_and_report(reference_run, run_scene):
    out, summary = reference_run
    for name in PRODUCTS:
        assert (out / name).is_file(), name
    assert is_valid_cog(out / "dsm.tif") and is_valid_cog(out / "ortho.tif")
    ply, las = read_ply(out / "merged.ply"), read_las(out / "merged.laz")
    assert len(las["points"]) == len(ply) == summary.num_points > 0
    frame = product_frame(out)
    assert frame.is_local and las["crs_wkt"] is None
    assert las["system_identifier"] == "d2hc local ground frame"
    assert ProductFrame.from_dict(json.loads(las["frame_json"])).to_dict() == frame.to_dict()
    np.testing.assert_allclose(las["points"], frame.from_file(ply.points), atol=0.0006)
    np.testing.assert_array_equal(las["colors"], ply.colors)
    np.testing.assert_array_equal(las["point_source_id"], ply.attributes["view"])
    np.testing.assert_array_equal(las["extra"]["c_geo"], ply.attributes["c_geo"])
    dsm, grid, crs, tags = read_raster(out / "dsm.tif")
    assert crs is None and tags["D2HC_FRAME"] == "local"
    rgba, ortho_grid, _, _ = read_raster(out / "ortho.tif")
    assert ortho_grid == grid and rgba.shape == (4, grid.height, grid.width)
    assert np.isfinite(dsm).mean() > 0.5 and (rgba[3] == 255).mean() > 0.5
    assert all(s.done == s.total for s in summary.stages), summary.stages


def test_the_report_a_run_leaves_describes_the_finished_run(reference_run):
    """The report stage writes the page before the driver returns: it still says complete, with
    the finish time and the whole elapsed time (not "running", "-" and "so far")."""
    out, summary = reference_run
    page = (out / "report.html").read_text()
    cells = dict(re.findall(r"<tr><td>([^<]+)</td><td>([^<]*)</td></tr>", page))
    assert cells["state"] == "complete", cells
    assert cells["finished"] != "-" and "so far" not in cells["elapsed"], cells
    state = json.loads((out / "run.json").read_text())
    assert state["state"] == "complete" and state["finished_unix"] >= state["started_unix"]


def test_the_dsm_of_true_depth_matches_the_survey_truth(run_scene, tmp_path, capsys):
    scene, meta = run_scene
    out = tmp_path / "true_depth"
    config = run_config(SYNC)
    seed_true_depth(read_scene(scene), out, config)
    assert run_pipeline(scene, out, config).complete
    errors = evaluate_dsm(out / "dsm.tif", scene / "gt_points.ply")
    assert errors["gsd_m"] == meta["gsd_m"]
    assert errors["within_tolerance"] > 0.85 and errors["median_abs_m"] < 0.2 * meta["gsd_m"]
    assert errors["completeness"] > 0.7
    assert main(["eval", "--dsm", str(out / "dsm.tif"), str(scene / "gt_points.ply")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["dsm"]["rmse_m"] == pytest.approx(errors["rmse_m"])


def test_the_plane_sweep_dsm_is_near_the_truth_but_worse(reference_run, run_scene):
    out, _ = reference_run
    scene, meta = run_scene
    errors = evaluate_dsm(out / "dsm.tif", scene / "gt_points.ply")
    assert errors["median_abs_m"] < 2 * meta["gsd_m"] and errors["within_tolerance"] > 0.3
    tighter = evaluate_dsm(out / "dsm.tif", scene / "gt_points.ply", gsd_m=meta["gsd_m"] / 4)
    assert tighter["within_tolerance"] < errors["within_tolerance"]


@pytest.fixture()
def copied_run(reference_run, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference_run[0], out)
    return out, json.loads((out / "run.json").read_text())["scene"]


def test_tiled_rasters_equal_untiled(reference_run, copied_run):
    reference = reference_run[0]
    out, scene = copied_run
    summary = run_pipeline(scene, out, run_config(SYNC, "tile.tile_size_m=30"),
                           restart_from="tile")
    assert summary.complete and summary.num_tiles >= 4
    plan = read_tile_plan(out)
    assert plan.raster == read_tile_plan(reference).raster
    for name in ("dsm.tif", "ortho.tif"):
        tiled, untiled = read_raster(out / name)[0], read_raster(reference / name)[0]
        np.testing.assert_array_equal(tiled, untiled, err_msg=name)
    np.testing.assert_array_equal(np.load(out / "rasters" / "coverage.npy"),
                                  np.load(reference / "rasters" / "coverage.npy"))


def test_restart_from_dsm_redoes_the_rasters_only(copied_run, capsys):
    out, scene = copied_run
    store = RunStore.open(out, REGISTRY)
    merged = store.done_record("merge", "run")
    before = read_raster(out / "dsm.tif")[0]
    (out / "ortho.tif").unlink()
    summary = run_pipeline(scene, out, run_config(SYNC), restart_from="dsm")
    assert summary.complete
    assert store.done_record("merge", "run") == merged            # not merged again
    stats = {s.stage: s for s in summary.stages}
    assert stats["dsm"].computed == stats["dsm"].total and stats["ortho"].computed > 0
    np.testing.assert_array_equal(read_raster(out / "dsm.tif")[0], before)
    assert (out / "ortho.tif").is_file()
    assert main(["status", str(out)]) == 0
    status = capsys.readouterr().out
    for stage in ("dsm", "ortho", "report"):
        assert f"  {stage}" in status


def test_a_lost_product_is_made_again_on_resume(copied_run):
    out, scene = copied_run
    (out / "dsm.tif").unlink()
    (out / "merged.laz").unlink()
    summary = run_pipeline(scene, out, run_config(SYNC))
    assert summary.complete and (out / "dsm.tif").is_file() and (out / "merged.laz").is_file()
    stats = {s.stage: s for s in summary.stages}
    assert stats["merge"].computed == 1 and stats["infer"].computed == 0


def test_laz_only_and_no_rasters(copied_run):
    out, scene = copied_run
    summary = run_pipeline(scene, out, run_config(SYNC, "merge.formats=[laz]", "dsm.enabled=false"),
                           restart_from="tile")
    assert summary.complete
    assert (out / "merged.laz").is_file() and not (out / "merged.ply").exists()
    assert summary.merged == out / "merged.laz"
    assert read_tile_plan(out).raster is None


def test_true_depth_needs_ground_truth_maps(run_scene, tmp_path):
    scene = tmp_path / "no_truth"
    shutil.copytree(run_scene[0], scene, ignore=shutil.ignore_patterns("rendered_depth_maps"))
    with pytest.raises(ValueError, match="has no ground-truth depth map"):
        seed_true_depth(read_scene(scene), tmp_path / "out", run_config(SYNC))
    assert not (tmp_path / "out").exists()
