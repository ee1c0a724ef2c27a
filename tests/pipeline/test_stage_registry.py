"""The stage registry: a new product is one stage declaration and one ``REGISTRY.register``
call, and invalidation follows the upstream graph (a changed stage config reruns that stage
and what reads it, nothing upstream and no sibling branch)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io.atomic import write_arrays_atomic
from pipeline.run_folder import read_tile_plan, tile_path
from pipeline.run_status import run_status
from pipeline.runner import run_pipeline
from pipeline.stages.rasters import raster_plan, tile_raster
from pipeline.stages.records import Task, task_key
from pipeline.stages.registry import REGISTRY
from pipeline.stages.spec import Output, Registry, Stage
from pipeline.stages.worker import run_keyed
from pipeline.store import IncompatibleStoreError
from run_helpers import run_args, run_config

SYNC = "cluster.scheduler_address=synchronous"
COUNTS_DIR = "point_counts"


# --- the toy stage: per tile, the number of fused points in each DSM cell of its core -----------
def _counts_path(out, tile_id: str) -> Path:
    return Path(out) / COUNTS_DIR / f"{tile_id}.npy"


def _plan(run) -> list[Task]:
    tile_plan = run.tile_plan
    if tile_plan is None or tile_plan.raster is None or not all(
            run.store.is_done("fuse", t.id) for t in tile_plan.tiles):
        return []
    done = set(run.store.done_keys("points"))
    return [Task(task_key("points", t.id, run.token), "points", (t.id,), _task, (run.ctx, t.id))
            for t in tile_plan.tiles if t.id not in done]


def _task(ctx, tile_id: str, *after):
    from fusion.dsm import cell_heights
    from pipeline.io.ply import read_ply

    def work(store):
        plan = raster_plan(ctx)
        sub = tile_raster(ctx, plan, tile_id)
        counts = np.zeros((0, 0), np.int32)
        if sub is not None:
            xyz = ctx.products.from_file(read_ply(tile_path(ctx.out, tile_id)).points)
            counts = cell_heights(xyz[:, :2], xyz[:, 2], sub, 50.0)[1]
        path = _counts_path(ctx.out, tile_id)
        path.parent.mkdir(exist_ok=True)
        write_arrays_atomic(path, counts)
        return {"points": int(counts.sum())}

    return run_keyed("points", tile_id, ctx, work)


def _outputs(out: Path, config: dict) -> list[Output]:
    return [Output(out / COUNTS_DIR, "fused points per DSM cell, per tile (NumPy)", "aux")]


POINTS = Stage(name="points", keyed_by="tile", upstream=("tile", "fuse"), plan=_plan,
               task=_task, outputs=_outputs)


@pytest.fixture()
def with_points_stage():
    REGISTRY.register(POINTS, before="report")      # the one registration call
    yield POINTS
    REGISTRY.unregister("points")


@pytest.fixture()
def copied_run(reference_run, tmp_path):
    """(a copy of the reference run's folder, its scene folder)."""
    out = tmp_path / "out"
    shutil.copytree(reference_run[0], out)
    return out, json.loads((out / "run.json").read_text())["scene"]


def _markers(out, stage) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / "done" / stage).glob("*.json")}


def _computed(summary) -> dict[str, int]:
    return {s.stage: s.computed for s in summary.stages}


# --- the registry as a graph ------------------------------------------------------------------
def test_downstream_follows_upstream_edges_not_registration_order():
    registry = Registry(REGISTRY)
    registry.register(POINTS, before="report")
    assert registry.names[-2:] == ("points", "report")
    assert registry.downstream("fuse") == ("fuse", "merge", "dsm", "ortho", "points", "report")
    assert registry.downstream("dsm") == ("dsm", "ortho", "report")        # not points
    assert registry.downstream("points") == ("points", "report")
    # a view stage computing some views leaves the other view stage's views alone
    assert registry.stale_after("infer") == ("report",)
    assert registry.stale_after("filter")[:2] == ("tile", "fuse")


def test_a_stage_must_come_after_its_upstream_and_have_a_new_name():
    registry = Registry(REGISTRY)
    with pytest.raises(ValueError, match="upstream .*'fuse'.* must be registered before it"):
        registry.register(POINTS, before="fuse")
    with pytest.raises(ValueError, match="'merge' is registered already"):
        registry.register(REGISTRY["merge"])
    with pytest.raises(ValueError, match="unknown stage 'nope'"):
        registry.register(POINTS, before="nope")
    with pytest.raises(ValueError, match="'fuse' is upstream of"):
        registry.unregister("fuse")


# --- a new product stage ------------------------------------------------------------------------
def test_a_registered_stage_runs_shows_in_status_and_restarts_alone(with_points_stage,
                                                                  copied_run, capsys):
    out, scene = copied_run
    summary = run_pipeline(scene, out, run_config(SYNC))
    assert summary.complete
    plan_tiles = [t.id for t in read_tile_plan(out).tiles]
    assert plan_tiles and all(_counts_path(out, t).is_file() for t in plan_tiles)
    total = sum(int(np.load(_counts_path(out, t)).sum()) for t in plan_tiles)
    assert total == summary.num_points        # every fused point lies in one cell of one tile
    # added to a finished run, only the new stage (and the report, which says so) computed
    assert {s: n for s, n in _computed(summary).items() if n} == {
        "points": len(plan_tiles), "report": 1}

    status = run_status(out, REGISTRY)
    points = next(s for s in status.stages if s.stage == "points")
    assert (points.done, points.total, points.failed) == (len(plan_tiles), len(plan_tiles), 0)
    assert main(["status", str(out)]) == 0
    assert any(line.split()[:2] == ["points", f"{len(plan_tiles)}/{len(plan_tiles)}"]
               for line in capsys.readouterr().out.splitlines())

    before = {s: _markers(out, s) for s in REGISTRY.names if s not in ("points", "report")}
    counts_before = {t: _counts_path(out, t).stat().st_mtime_ns for t in plan_tiles}
    capsys.readouterr()
    assert main(["run", scene, str(out), "--no-progress", "--restart-from", "points",
                 *run_args(SYNC)]) == 0
    printed = capsys.readouterr().out
    for line in printed.splitlines():      # the summary table: stage done/total ... computed
        fields = line.split()
        if fields and fields[0] in REGISTRY.names:
            computed = int(fields[3])
            assert computed == {"points": len(plan_tiles), "report": 1}.get(fields[0], 0), line
    assert {s: _markers(out, s) for s in before} == before      # nothing else was redone
    assert all(_counts_path(out, t).stat().st_mtime_ns != counts_before[t] for t in plan_tiles)


# --- invalidation derived from the graph ------------------------------------------------------
def test_a_changed_stage_config_reruns_it_and_its_downstream_only(with_points_stage, copied_run):
    out, scene = copied_run
    assert run_pipeline(scene, out, run_config(SYNC)).complete      # points done too

    # the DSM's percentile: dsm and the orthophoto on it are stale; the points branch is not
    with pytest.raises(IncompatibleStoreError, match=r"results of dsm, ortho, report would"):
        run_pipeline(scene, out, run_config(SYNC, "dsm.percentile=50"))
    upstream = {s: _markers(out, s) for s in ("infer", "filter", "tile", "fuse", "merge",
                                              "points")}
    summary = run_pipeline(scene, out, run_config(SYNC, "dsm.percentile=50"),
                           restart_from="dsm")
    assert summary.complete
    computed = _computed(summary)
    assert computed["dsm"] == summary.num_tiles + 1
    assert computed["ortho"] == summary.num_tiles + 2
    assert {s: computed[s] for s in upstream} == {s: 0 for s in upstream}
    assert {s: _markers(out, s) for s in upstream} == upstream

    # fusion's confidences: every stage reading the tiles reruns, nothing upstream of fuse
    with pytest.raises(IncompatibleStoreError,
                       match=r"results of fuse, merge, dsm, ortho, points, report would"):
        run_pipeline(scene, out, run_config(SYNC, "dsm.percentile=50", "fuse.confidences=false"))
    upstream = {s: _markers(out, s) for s in ("infer", "filter", "tile")}
    summary = run_pipeline(scene, out, run_config(SYNC, "dsm.percentile=50",
                                                  "fuse.confidences=false"), restart_from="fuse")
    assert summary.complete
    computed = _computed(summary)
    assert computed["fuse"] == computed["points"] == summary.num_tiles
    assert computed["merge"] == 1 and computed["dsm"] == summary.num_tiles + 1
    assert {s: computed[s] for s in upstream} == {s: 0 for s in upstream}
    assert {s: _markers(out, s) for s in upstream} == upstream
