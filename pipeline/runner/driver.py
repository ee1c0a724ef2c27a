"""The driver of ``d2hc run``: prepare the run folder, plan each phase, execute it, summarise.

Phases, each planned from what the store says is done, then executed (``execute``):

1. verify (when resuming): read back the chunks of views marked done; damaged ones are redone.
2. infer + filter, in one graph (a filter task waits for its views' and neighbours' infer).
3. tile: one task cuts the ground plane and assigns views to tiles (``OUT/tiles.json``).
4. fuse: one task per tile with views; each writes ``OUT/tiles/<id>.ply``.
5. merge: one task streams the tiles into ``OUT/merged.ply``, then ``OUT/merged.laz``.
6. dsm: per tile, the cells of the raster in its core; then the mosaic ``OUT/dsm.tif``.
7. ortho: the same for ``OUT/ortho.tif``, on the DSM.
8. report: ``OUT/report.html``, whenever the run computed something.

Results downstream of work redone in this run are cleared first: a filter redone means the
tile plan (and so fuse and merge) is redone; a fuse redone means merge and the rasters are
redone; a DSM redone means the orthophoto is redone. A view whose filter ran without some
neighbours' depth (their infer had failed) is filtered again once those neighbours are
retried. The driver writes ``OUT/run.json`` (state, times, the cluster's task slots; read by
``d2hc status``), appends each finished task's report to ``OUT/tasks.jsonl``, and refuses to
start while another live driver holds the folder.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import socket
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from configs.loader import to_dict
from pipeline.config import STAGE_SECTIONS, RunConfig, config_yaml, crs_wkt, stage_config
from pipeline.fingerprint import config_fingerprint, file_fingerprint, scene_fingerprint
from pipeline.disk import (RunFolderError, check_run_folder, disk_error_message, folder_bytes,
                           is_disk_error, refuse_url, run_bytes_estimate, warn_if_short_of_space)
from pipeline.georef import check_scene_in_crs
from pipeline.io.atomic import write_text_atomic
from pipeline.run_folder import (CONFIG_FILE, DSM_FILE, ORTHO_FILE, ORTHO_GAINS, RASTER_DIR,
                                 REPORT_FILE, RUN_STATE_FILE, TASK_LOG_FILE, WORK_DIR,
                                 driver_alive, raster_products, read_run_state, read_tile_plan,
                                 tile_keys_path, tile_path)
from pipeline.run_status import stage_totals
from pipeline.runner import cluster as clusters
from pipeline.runner import plan as planning
from pipeline.runner import raster_stages
from pipeline.runner.execute import (DependencyFailed, Outcome, Progress, SchedulerLost,
                                     run_in_process, run_on_dask)
from pipeline.runner.raster_stages import GAINS_KEY, MOSAIC_KEY
from pipeline.runner.tasks import RunContext, TaskReport
from pipeline.scene import Scene
from pipeline.sizing import describe_sizing, resolve_max_size
from pipeline.store import STAGE_NAMES, FailureRecord, RunStore
from pipeline.view_cost import estimate_line
from tiling import ProductFrame, crs_ground_frame, ground_frame_from_cameras

log = logging.getLogger("d2hc.run")

# Exit statuses of ``d2hc run`` (also in the command's help).
EXIT_COMPLETE, EXIT_CRASHED, EXIT_USAGE, EXIT_INCOMPLETE = 0, 1, 2, 3


@dataclass(frozen=True)
class StageStats:
    """One stage at the end of a run: keys done / total (None: unknown), failed keys, and what
    this run did (computed, skipped keys; wall seconds of its phase; seconds inside tasks)."""

    stage: str
    done: int
    total: int | None
    failed: int
    computed: int = 0
    skipped: int = 0
    wall_s: float = 0.0
    task_s: float = 0.0


@dataclass(frozen=True)
class RunSummary:
    """What ``run_pipeline`` returns and ``d2hc run`` prints."""

    out: Path
    scene: Path
    num_views: int
    height: int
    width: int
    stages: tuple[StageStats, ...]
    num_tiles: int
    num_points: int
    merged: Path | None
    complete: bool
    elapsed_s: float
    scheduler: str
    failures: tuple[FailureRecord, ...] = ()
    reports: tuple[TaskReport, ...] = field(default=(), repr=False)
    products: tuple[Path, ...] = ()
    """The product files the run folder holds: merged clouds, DSM, orthophoto, report."""

    @property
    def exit_status(self) -> int:
        return EXIT_COMPLETE if self.complete else EXIT_INCOMPLETE



# --- preparing the run folder -------------------------------------------------------------------

def _write_run_state(out: Path, state: dict) -> None:
    """``OUT/run.json``; on a full disk only logged (the error that filled it is the one to tell),
    and a state that is no longer "running" removes the old file (unlinking needs no space), so
    that it does not go on claiming the folder for this process."""
    try:
        write_text_atomic(out / RUN_STATE_FILE, json.dumps(state, indent=1))
    except OSError as exc:
        if not is_disk_error(exc):
            raise
        log.warning("could not write %s: %s", out / RUN_STATE_FILE, exc)
        if state.get("state") != "running":
            with contextlib.suppress(OSError):
                (out / RUN_STATE_FILE).unlink()


def scene_size(scene: Scene) -> tuple[int, int]:
    """(height, width) shared by all views; ValueError naming two views that differ."""
    sizes = {(v.height, v.width): v.name for v in scene.views}
    if len(sizes) != 1:
        (a, na), (b, nb) = list(sizes.items())[:2]
        raise ValueError(f"scene {scene.root}: views differ in size (view {na} is {a[1]}x{a[0]}, "
                         f"view {nb} is {b[1]}x{b[0]}); set scene.max_size_px so that all match")
    return next(iter(sizes))


def resolved_config(config: RunConfig, scene: Scene, log_choices: bool = False) -> RunConfig:
    """``config`` as a run of ``scene`` records and fingerprints it: ``scene.max_size_px: auto``
    replaced by the size it chose, ``scene.crs`` from a georeferenced workspace."""
    config = _with_scene_crs(config, scene)
    sizing = describe_sizing(config.scene.max_size_px, scene)   # None unless "auto"
    if sizing and log_choices:
        log.info("%s", sizing)
    return replace(config, scene=replace(
        config.scene, max_size_px=resolve_max_size(config.scene.max_size_px, scene)))


def _with_scene_crs(config: RunConfig, scene: Scene) -> RunConfig:
    """``config`` with ``scene.crs`` from the scene's files (a georeferenced ``d2hc sfm``
    workspace) when the config sets none; ValueError when the two name different CRSs."""
    if scene.crs is None:
        return config
    if config.scene.crs is None:
        log.info("scene %s is georeferenced in %s (d2hc sfm): products in that CRS", scene.root,
                 scene.crs)
        return replace(config, scene=replace(config.scene, crs=scene.crs))
    import pyproj

    if not pyproj.CRS.from_user_input(config.scene.crs).equals(pyproj.CRS.from_user_input(scene.crs)):
        raise ValueError(f"scene.crs {config.scene.crs!r}: the scene {scene.root} is "
                         f"georeferenced in {scene.crs} (its d2hc_sfm.json); expected that CRS "
                         "or no scene.crs")
    return config


def checkpoint_fingerprint(config: RunConfig) -> str:
    """sha256 of the checkpoint file (network; and of the narrow pass's unless model.passes is
    single), or a constant naming the plane sweep."""
    if config.model.estimator != "network":
        return f"none:{config.model.estimator}"
    from pipeline.inference import checkpoint_path, narrow_checkpoint_path, narrow_pass_available

    main = file_fingerprint(checkpoint_path(config.model))
    if not narrow_pass_available(config.model):
        return main
    return f"{main}+narrow:{file_fingerprint(narrow_checkpoint_path(config.model))}"


def fingerprints(scene: Scene, config: RunConfig, checkpoint: str) -> dict[str, str]:
    """The run store's fingerprints (``pipeline.store.FINGERPRINT_NAMES``) of this run."""
    out = {"scene": scene_fingerprint(scene), "checkpoint": checkpoint}
    out.update({name: config_fingerprint(stage_config(config, name)) for name in STAGE_SECTIONS})
    return out


@dataclass(frozen=True, eq=False)
class PreparedRun:
    """A run folder ready for planning: its store, scene and task context."""

    store: RunStore
    scene: Scene
    ctx: RunContext
    resumed: bool


def prepare_run(scene_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                restart_from: str | None = None) -> PreparedRun:
    """Read the scene, open (or create) the store, write ``OUT/config.yaml``.

    Raises ``IncompatibleStoreError`` when the store was made with inputs this config changes
    and ``restart_from`` does not cover them, and ValueError when another driver is running.
    """
    from pipeline.inference import resolve_estimator
    from pipeline.readers import read_scene

    config = replace(config, model=resolve_estimator(config.model))
    refuse_url(out)
    out, scene_path = Path(out).resolve(), Path(scene_path).resolve()
    check_run_folder(out)
    if out == scene_path:
        raise RunFolderError(f"OUT {out} is the scene folder; expected a run folder of its own "
                             "(the run's store, tiles and products would mix with the inputs)")
    state = read_run_state(out) if out.exists() else None
    if driver_alive(state):
        raise ValueError(f"{out} is in use by another d2hc run (pid {state['pid']}, started "
                         f"{state.get('started_utc')}); wait for it or stop it first")
    if restart_from is not None and restart_from not in STAGE_NAMES:
        raise ValueError(f"--restart-from {restart_from!r}: stages are {', '.join(STAGE_NAMES)}")
    work_dir = out / WORK_DIR
    created = not out.exists()
    try:   # a scene refused here leaves no folder behind (undistorting may have made one)
        scene = read_scene(scene_path, work_dir=work_dir, max_size=config.scene.max_size_px,
                           multiple=config.scene.size_multiple)
        if len(scene) == 0:
            raise ValueError(f"scene {scene_path} has no views")
        height, width = scene_size(scene)
        config = resolved_config(config, scene, log_choices=True)
        if config.scene.crs is not None:
            check_scene_in_crs(scene.to_file_coordinates(
                np.stack([v.center_world for v in scene.views])), config.scene.crs)
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    warn_if_short_of_space(out, run_bytes_estimate(len(scene), height, width) - folder_bytes(out),
                           log)
    checkpoint = checkpoint_fingerprint(config)
    prints = fingerprints(scene, config, checkpoint)
    resumed = (out / "store.zarr" / "zarr.json").exists()
    store = RunStore.create_or_open(out, len(scene), height, width, prints, to_dict(config),
                                    restart_from=restart_from)
    write_text_atomic(out / CONFIG_FILE, "# resolved config of the last d2hc run in this folder\n"
                       + config_yaml(config))
    if log.isEnabledFor(logging.INFO) and len(store.done_keys("infer")) < len(scene):
        log.info("%s", estimate_line(config, scene))   # about a second of measuring
    cameras = np.stack([v.cam_from_world for v in scene.views])
    if config.scene.crs is None:
        frame = ground_frame_from_cameras(cameras, method=config.ground.up_method)
        products = ProductFrame.build(frame, scene.world_offset, None)
    else:  # the scene is in the CRS: its Z is up
        frame = crs_ground_frame(cameras)
        products = ProductFrame.build(frame, scene.world_offset, crs_wkt(config.scene.crs))
    ctx = RunContext(out=str(out), scene_path=str(scene_path), work_dir=str(work_dir),
                     scene_fingerprint=prints["scene"], checkpoint_fingerprint=checkpoint,
                     ground_frame=frame.to_dict(), product_frame=products.to_dict(),
                     config=config)
    return PreparedRun(store, scene, ctx, resumed)


# --- executing phases ---------------------------------------------------------------------------
class _Phases:
    """Executes task lists on the client (or in process), records failures and statistics."""

    def __init__(self, run: PreparedRun, client, progress: bool):
        self.run, self.client, self.progress = run, client, progress
        self.reports: list[TaskReport] = []
        self.stats: dict[str, dict] = {}
        self.started = time.time()

    def _log_task(self, report: TaskReport) -> None:
        """One line of ``OUT/tasks.jsonl`` per finished task (the report's timeline); a line
        lost to a full disk is only logged."""
        line = json.dumps({**asdict(report), "run_started_unix": self.started})
        try:
            with open(Path(self.run.ctx.out) / TASK_LOG_FILE, "a") as f:
                f.write(line + "\n")
        except OSError as exc:
            log.warning("could not append to %s: %s", TASK_LOG_FILE, exc)

    @property
    def computed_anything(self) -> bool:
        """Whether a stage (not a read-back check) computed a key in this run."""
        return any(entry["computed"] for stage, entry in self.stats.items()
                   if not stage.startswith("verify_"))

    def execute(self, tasks: Sequence, totals: dict[str, tuple[int, int]]) -> list[Outcome]:
        if not tasks:
            return []
        started = time.time()
        bars = Progress(totals, self.progress)
        try:
            if self.client is None:
                outcomes = run_in_process(tasks, bars)
            else:
                outcomes = run_on_dask(self.client, tasks, bars,
                                       retries=self.run.ctx.config.cluster.task_retries)
        finally:
            bars.close()
        for outcome in outcomes:
            self._record(outcome)
        for stage in {t.stage for t in tasks}:   # from the phase's start to the stage's last task
            last = max(o.finished for o in outcomes if o.task.stage == stage)
            self.stats[stage]["wall_s"] += last - started
        return outcomes

    def _record(self, outcome: Outcome) -> None:
        stage = outcome.task.stage
        entry = self.stats.setdefault(stage, {"computed": 0, "skipped": 0, "wall_s": 0.0,
                                              "task_s": 0.0})
        if outcome.report is not None:
            self.reports.append(outcome.report)
            self._log_task(outcome.report)
            entry["computed"] += len(outcome.report.computed)
            entry["skipped"] += len(outcome.report.skipped)
            entry["task_s"] += outcome.report.seconds
            return
        error = outcome.error
        if is_disk_error(error):
            raise error            # a full or read-only disk stops the run (run_pipeline says so)
        message = str(error) if isinstance(error, DependencyFailed) else error
        log.warning("task %s failed: %s: %s", outcome.task.key, type(error).__name__, error)
        if stage.startswith("verify_"):
            return
        store = self.run.store
        for item in outcome.task.items:
            if not store.is_done(stage, item):
                store.mark_failed(stage, item, message)


def _view_totals(store: RunStore, stages: Sequence[str]) -> dict[str, tuple[int, int]]:
    num_views = store.shape[0]
    return {s: (len(store.done_keys(s)), num_views) for s in stages}


def _verify(phases: _Phases) -> None:
    """Phase 1: chunks of done views read back; tile files and the merged cloud checked."""
    from pipeline.io.las import read_las_point_count
    from pipeline.io.ply_merge import read_ply_header

    run = phases.run
    store, token = run.store, planning.run_token()
    tasks = []
    for stage in ("infer", "filter"):
        tasks += planning.plan_verify(run.ctx, stage, store.done_keys(stage), token)
    outcomes = phases.execute(tasks, {})
    damaged = sorted({v for o in outcomes if o.report for v in o.report.failed})
    if damaged:
        log.warning("%d views had missing or corrupt chunks and are redone: %s", len(damaged),
                    damaged[:20])
    def counts_match(path: Path, stage: str, key: str) -> bool:  # the count its marker holds
        try:
            count = (read_ply_header(path).count if path.suffix == ".ply"
                     else read_las_point_count(path))
        except (OSError, ValueError):
            return False
        return count == (store.done_record(stage, key) or {}).get("num_points")

    def keys_match(tile_id: str) -> bool:                      # one merge key per point
        try:
            keys = np.load(tile_keys_path(run.ctx.out, tile_id), mmap_mode="r")
        except (OSError, ValueError):
            return False
        return keys.shape == ((store.done_record("fuse", tile_id) or {}).get("num_points"),)

    for tile_id in store.done_keys("fuse"):
        if not (counts_match(tile_path(run.ctx.out, tile_id), "fuse", tile_id)
                and keys_match(tile_id)):
            log.warning("tile %s: its PLY or merge keys are missing or damaged; it is fused again",
                        tile_id)
            store.forget("fuse", tile_id)
    merge = run.ctx.config.merge
    if store.is_done("merge", "run"):
        for path in (merge.path(run.ctx.out, fmt) for fmt in merge.formats):
            if not counts_match(path, "merge", "run"):
                log.warning("%s is missing or damaged; it is merged again", path)
                store.restart_from("merge")
                break
    if store.is_done("ortho", GAINS_KEY) and not (Path(run.ctx.out) / RASTER_DIR
                                                  / ORTHO_GAINS).is_file():
        log.warning("the orthophoto's exposure gains are missing; the orthophoto is made again")
        store.restart_from("ortho")
    for stage in ("dsm", "ortho"):
        products = raster_products(run.ctx.out, stage)
        if store.is_done(stage, MOSAIC_KEY) and not all(p.is_file() for p in products):
            log.warning("the %s products %s are missing; they are made again", stage,
                        ", ".join(p.name for p in products))
            store.forget(stage, MOSAIC_KEY)


def _view_phase(phases: _Phases) -> None:
    """Phase 2: infer and filter whatever is not done."""
    run = phases.run
    store, num_views = run.store, len(run.scene)
    infer_done = set(store.done_keys("infer"))
    filter_done = set(store.done_keys("filter"))
    incomplete = {v for v in filter_done
                  if (store.done_record("filter", v) or {}).get("missing_neighbors")}
    for v in sorted(incomplete):  # filtered without some neighbours: their infer is retried now
        store.forget("filter", v)
    pending_infer = sorted(set(range(num_views)) - infer_done)
    pending_filter = sorted(set(range(num_views)) - (filter_done - incomplete))
    if pending_filter and store.done_keys("tile"):
        log.info("%d views are filtered anew: the tile plan, tiles and merged cloud will be redone",
                 len(pending_filter))
        store.restart_from("tile")
    tasks = planning.plan_view_stages(run.ctx, run.scene, pending_infer, pending_filter,
                                      planning.run_token())
    phases.execute(tasks, _view_totals(store, ("infer", "filter")))


def _tile_phases(phases: _Phases) -> None:
    """Phases 3 to 5: tile, fuse, merge."""
    run = phases.run
    store, ctx = run.store, run.ctx
    plan = read_tile_plan(ctx.out)
    if store.is_done("tile", "run") and (plan is None
                                         or list(plan.views) != store.done_keys("filter")):
        log.info("the tile plan does not match the filtered views: tiling again")
        store.restart_from("tile")
    if not store.is_done("tile", "run"):
        store.restart_from("tile")  # tiles and merged cloud of an older plan are stale
        phases.execute(planning.plan_tile(ctx, planning.run_token()), {"tile": (0, 1)})
        plan = read_tile_plan(ctx.out)
    if not store.is_done("tile", "run") or plan is None:
        return
    done = set(store.done_keys("fuse"))
    pending = [t for t in plan.tiles if t.id not in done]
    if pending:
        if store.is_done("merge", "run"):
            store.restart_from("merge")
        phases.execute(planning.plan_fuse(ctx, plan, pending, planning.run_token()),
                       {"fuse": (len(plan.tiles) - len(pending), len(plan.tiles))})
    if all(store.is_done("fuse", t.id) for t in plan.tiles) and not store.is_done("merge", "run"):
        phases.execute(planning.plan_merge(ctx, plan, planning.run_token()), {"merge": (0, 1)})


def _raster_phases(phases: _Phases) -> None:
    """Phases 6 and 7: dsm and ortho, each its tiles then its mosaic. A DSM redone means the
    orthophoto (which lies on it) is redone."""
    run = phases.run
    store, ctx = run.store, run.ctx
    plan = read_tile_plan(ctx.out)
    if not store.is_done("merge", "run") or plan is None or plan.raster is None:
        return
    for stage in ("dsm", "ortho") if ctx.config.ortho.enabled else ("dsm",):
        done = set(store.done_keys(stage))
        pending = [t for t in plan.tiles if t.id not in done]
        gains = stage == "ortho" and GAINS_KEY not in done
        if gains:                       # every tile divides out the gains
            store.restart_from("ortho")
            pending = list(plan.tiles)
        if pending or MOSAIC_KEY not in done:
            store.forget(stage, MOSAIC_KEY)
            if stage == "dsm":
                store.restart_from("ortho")
            views_of = (raster_stages.ortho_view_sets(ctx, store, run.scene, plan)
                        if stage == "ortho" else None)
            total = stage_totals(len(run.scene), plan, store.config)[stage]
            phases.execute(planning.plan_rasters(ctx, stage, plan, pending, gains,
                                                 planning.run_token(), views_of),
                           {stage: (total - len(pending) - 1 - gains, total)})
        if not store.is_done(stage, MOSAIC_KEY):
            return


def _report_phase(phases: _Phases) -> None:
    """Phase 8: ``OUT/report.html``, again whenever this run computed something."""
    store = phases.run.store
    if phases.computed_anything or not store.is_done("report", "run"):
        store.forget("report", "run")
        phases.execute(planning.plan_report(phases.run.ctx, planning.run_token()),
                       {"report": (0, 1)})


@contextlib.contextmanager
def _client_for(config: RunConfig, client):
    if client is not None:
        client.register_plugin(clusters.WorkerSetup(config.model.torch_threads,
                                                     clusters.workers_per_host(client)))
        yield client
        return
    with clusters.open_client(config.cluster, config.model.torch_threads) as own:
        yield own


def summarize(run: PreparedRun, phases: _Phases | None, elapsed_s: float,
              scheduler: str) -> RunSummary:
    """Per-stage counts from the store plus what this run's tasks reported."""
    store, ctx = run.store, run.ctx
    plan = read_tile_plan(ctx.out) if store.is_done("tile", "run") else None
    num_views, height, width = store.shape
    totals = stage_totals(num_views, plan, store.config)
    stats = phases.stats if phases else {}
    stages = []
    for stage, done, failed, _ in store.summary():
        s = stats.get(stage, {})
        stages.append(StageStats(stage, done, totals[stage], failed, s.get("computed", 0),
                                 s.get("skipped", 0), s.get("wall_s", 0.0), s.get("task_s", 0.0)))
    complete = all(s.total is not None and s.done == s.total for s in stages)
    merge_record = store.done_record("merge", "run") if store.is_done("merge", "run") else None
    merge = ctx.config.merge
    merged = merge.path(ctx.out, merge.formats[0]) if merge_record else None
    products = [merge.path(ctx.out, f) for f in merge.formats]
    products += [Path(ctx.out) / name for name in (DSM_FILE, ORTHO_FILE, REPORT_FILE)]
    return RunSummary(out=Path(ctx.out), scene=Path(ctx.scene_path), num_views=num_views,
                      height=height, width=width, stages=tuple(stages),
                      num_tiles=0 if plan is None else len(plan.tiles),
                      num_points=int(merge_record["num_points"]) if merge_record else 0,
                      merged=merged, complete=complete, elapsed_s=elapsed_s, scheduler=scheduler,
                      failures=tuple(store.failures()),
                      reports=tuple(phases.reports) if phases else (),
                      products=tuple(p for p in products if p.is_file()))


def run_pipeline(scene_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                 restart_from: str | None = None, client=None, progress: bool = False) -> RunSummary:
    """Run (or continue) the whole pipeline on ``scene_path`` into the folder ``out``.

    ``client``: an existing ``distributed.Client`` to use; None = what ``config.cluster`` says
    (a LocalCluster, a scheduler address, or ``synchronous``). Per-key failures are recorded
    and the run goes on; ``RunSummary.complete`` says whether every stage finished.
    """
    clock, started = time.perf_counter(), time.time()
    try:
        return _run_pipeline(scene_path, out, config, restart_from, client, progress, clock,
                             started)
    except OSError as exc:
        if not is_disk_error(exc):
            raise
        needed = None
        try:
            shape = RunStore.open(out).shape
            needed = run_bytes_estimate(*shape)
        except (OSError, ValueError):
            pass
        raise RunFolderError(disk_error_message(exc, Path(out).resolve(), needed)) from exc


def _run_pipeline(scene_path, out, config, restart_from, client, progress, clock, started
                  ) -> RunSummary:
    run = prepare_run(scene_path, out, config, restart_from)
    out = Path(run.ctx.out)
    state = {"state": "running", "pid": os.getpid(), "host": socket.gethostname(),
             "scene": run.ctx.scene_path, "started_unix": started,
             "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started))}
    _write_run_state(out, state)
    phases, scheduler = None, ""
    try:
        with _client_for(config, client) as active:
            scheduler = clusters.describe_client(active)
            log.info("%s", scheduler)
            state["scheduler"] = scheduler
            state.update(clusters.task_slots(active))   # read by d2hc status's estimate
            _write_run_state(out, state)
            if config.cluster.use_gpu and active is not None and not clusters.gpu_workers(active):
                log.warning("cluster.use_gpu: no worker has the resource GPU yet; infer tasks "
                            "wait for one (start workers with --resources GPU=1)")
            phases = _Phases(run, active, progress)
            if run.resumed and config.cluster.verify_on_resume:
                _verify(phases)
            _view_phase(phases)
            _tile_phases(phases)
            _raster_phases(phases)
            # the report describes the finished run: its outcome is recorded before the page
            # is written (and again after, should the report itself fail)
            _record_outcome(state, summarize(run, phases, time.perf_counter() - clock,
                                             scheduler), before_report=True)
            _write_run_state(out, state)
            _report_phase(phases)
        summary = summarize(run, phases, time.perf_counter() - clock, scheduler)
        _record_outcome(state, summary, before_report=False)
        return summary
    except BaseException as exc:
        stopped = isinstance(exc, (KeyboardInterrupt, SchedulerLost))   # resumable, not a fault
        state.update({"state": "stopped" if stopped else "failed", "finished_unix": time.time(),
                      "error": f"{type(exc).__name__}: {exc}"})
        raise
    finally:
        _write_run_state(out, state)


def _record_outcome(state: dict, summary: RunSummary, before_report: bool) -> None:
    """``state`` (``OUT/run.json``) says how the run ended: complete when every stage is done
    (before the report: every stage but the report, which is being written), else
    incomplete."""
    stages = [s for s in summary.stages if not (before_report and s.stage == "report")]
    complete = all(s.total is not None and s.done == s.total for s in stages)
    state.update({"state": "complete" if complete else "incomplete",
                  "finished_unix": time.time(),
                  "stage_wall_s": {s.stage: round(s.wall_s, 3) for s in summary.stages}})
