"""The driver of ``d2hc run``: prepare the run folder, then one loop over the stage registry
(``pipeline.stages.registry``), then the summary.

When resuming, every stage's ``verify`` first drops the keys whose outputs are missing or
damaged (view chunks are read back by tasks). Then, stage after stage in registry order, the
stage's ``plan`` says which tasks are still to do (none when its upstream is not complete);
they are executed (``execute``) on the cluster or in this process. Consecutive stages keyed by
view are planned into one graph (a filter task waits only for the infer tasks of its views
and neighbours), every other stage runs once the stages before it have.

Invalidation is derived from the graph: before a stage computes keys in this run, the stages
downstream of it are cleared (``Registry.stale_after``): a filter redone means the tile plan
(and so fuse, merge and the rasters) is redone; a fuse redone means merge and the rasters are
redone; a DSM redone means the orthophoto is redone. A view whose filter ran without some
neighbours' depth (their infer had failed) is filtered again once those neighbours are
retried. A stage that describes the run (the report) is planned after the driver recorded
the run's outcome. The driver writes ``OUT/run.json`` (state, times, the cluster's task slots;
read by ``d2hc status``), appends each finished task's report to ``OUT/tasks.jsonl``, and
refuses to start while another live driver holds the folder.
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
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from configs.loader import to_dict
from pipeline.cluster_sizing import SYNCHRONOUS
from pipeline.config import RunConfig, config_yaml, crs_wkt, stage_config
from pipeline.fingerprint import config_fingerprint, file_fingerprint, scene_fingerprint
from pipeline.disk import (RunFolderError, check_run_folder, disk_error_message, is_disk_error,
                           refuse_url, run_bytes_estimate, warn_if_short_of_space)
from pipeline.exit_status import EXIT_COMPLETE, EXIT_INCOMPLETE
from pipeline.georef import check_scene_in_crs
from pipeline.run_folder import (CONFIG_FILE, RUN_STATE_FILE, TASK_LOG_FILE, driver_alive,
                                 read_run_state, read_tile_plan, work_folder)
from pipeline.run_location import RunLocation, run_location
from pipeline.run_status import stage_totals
from pipeline.runner import cluster as clusters
from pipeline.runner.execute import (DependencyFailed, Outcome, Progress, SchedulerLost,
                                     run_in_process, run_on_dask)
from pipeline.runner.timings import DriverTimes
from pipeline.scene import Scene
from pipeline.scene.sizing import describe_sizing, resolve_max_size
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, run_token
from pipeline.stages.registry import REGISTRY
from pipeline.stages.spec import Registry, Stage
from pipeline.stages.verify import read_back_here
from pipeline.store import FailureRecord, RunStore
from pipeline.task_sizing import task_sizes
from pipeline.view_cost import scene_estimate, view_seconds
from tiling import ProductFrame, crs_ground_frame, ground_frame_from_cameras

log = logging.getLogger("d2hc.run")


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

    out: Path | str
    """The run folder (its URL on object storage; so are ``merged`` and ``products`` then)."""
    scene: Path
    num_views: int
    height: int
    width: int
    stages: tuple[StageStats, ...]
    num_tiles: int
    num_points: int
    merged: Path | str | None
    complete: bool
    elapsed_s: float
    scheduler: str
    failures: tuple[FailureRecord, ...] = ()
    reports: tuple[TaskReport, ...] = field(default=(), repr=False)
    products: tuple[Path | str, ...] = ()
    """The product files the run folder holds: merged clouds, DSM, orthophoto, report."""
    driver_s: dict = field(default_factory=dict)
    """Seconds of the driver's own work by activity (``timings.DriverTimes``): prepare, plan,
    submit, record, verify_plan and verify (the whole read-back phase of a resume)."""

    @property
    def exit_status(self) -> int:
        return EXIT_COMPLETE if self.complete else EXIT_INCOMPLETE



# --- preparing the run folder -------------------------------------------------------------------

def _write_run_state(out: RunLocation, state: dict) -> None:
    """``OUT/run.json``; on a full disk only logged (the error that filled it is the one to tell),
    and a state that is no longer "running" removes the old file (unlinking needs no space), so
    that it does not go on claiming the folder for this process."""
    try:
        out.write_text(RUN_STATE_FILE, json.dumps(state, indent=1))
    except OSError as exc:
        if not is_disk_error(exc):
            raise
        log.warning("could not write %s: %s", out.display(RUN_STATE_FILE), exc)
        if state.get("state") != "running":
            with contextlib.suppress(OSError):
                out.remove(RUN_STATE_FILE)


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


def fingerprints(scene: Scene, config: RunConfig, checkpoint: str,
                 registry: Registry = REGISTRY) -> dict[str, str]:
    """The run store's fingerprints of this run (``Registry.fingerprint_names``): the scene's,
    the checkpoint's and each stage's config."""
    out = {"scene": scene_fingerprint(scene), "checkpoint": checkpoint}
    out.update({stage.config_fingerprint: config_fingerprint(stage_config(config, stage))
                for stage in registry if stage.config_fingerprint})
    return out


@dataclass(frozen=True, eq=False)
class PreparedRun:
    """A run folder ready for planning: its store, scene and task context."""

    store: RunStore
    scene: Scene
    ctx: RunContext
    resumed: bool
    view_seconds: float | None = None
    """The start-up estimate of one view's inference, seconds (None: not measured)."""


def prepare_run(scene_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                restart_from: str | None = None, registry: Registry = REGISTRY) -> PreparedRun:
    """Read the scene, open (or create) the store of ``registry``'s stages, write
    ``OUT/config.yaml``.

    Raises ``IncompatibleStoreError`` when the store was made with inputs this config changes
    and ``restart_from`` does not cover them, and ValueError when another driver is running.
    """
    from pipeline.inference import resolve_estimator
    from pipeline.scene.readers import read_run_scene

    config = replace(config, model=resolve_estimator(config.model))
    location = _location(out)
    out, scene_path = location.folder, Path(scene_path).resolve()
    if out == scene_path:
        raise RunFolderError(f"OUT {out} is the scene folder; expected a run folder of its own "
                             "(the run's store, tiles and products would mix with the inputs)")
    state = read_run_state(out) if not location.is_local or out.exists() else None
    if driver_alive(state):
        raise ValueError(f"{out} is in use by another d2hc run (pid {state['pid']}, started "
                         f"{state.get('started_utc')}); wait for it or stop it first")
    if restart_from is not None and restart_from not in registry:
        raise ValueError(f"--restart-from {restart_from!r}: stages are "
                         f"{', '.join(registry.names)}")
    work_dir = work_folder(out)
    created = location.is_local and not out.exists()
    try:   # a scene refused here leaves no folder behind (undistorting may have made one)
        scene = read_run_scene(scene_path, config.scene, work_dir=work_dir)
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
    if location.is_local:
        warn_if_short_of_space(out, run_bytes_estimate(len(scene), height, width), log)
    checkpoint = checkpoint_fingerprint(config)
    prints = fingerprints(scene, config, checkpoint, registry)
    resumed = location.exists("store.zarr/zarr.json")
    store = RunStore.create_or_open(out, registry, len(scene), height, width, prints,
                                    to_dict(config), restart_from=restart_from)
    location.write_text(CONFIG_FILE, "# resolved config of the last d2hc run in this folder\n"
                        + config_yaml(config))
    view_s = None
    if len(store.done_keys("infer")) < len(scene) and (
            log.isEnabledFor(logging.INFO) or config.cluster.infer_views_per_task == "auto"):
        cost, line = scene_estimate(config, scene)   # about a second of measuring
        log.info("%s", line)
        view_s = None if cost is None else view_seconds(cost)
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
                     config=config, registry=registry)
    return PreparedRun(store, scene, ctx, resumed, view_s)


def sized_tasks(run: PreparedRun, threads: int) -> PreparedRun:
    """``run`` with auto ``cluster.infer_views_per_task`` / ``filter_views_per_task`` resolved
    (``pipeline.task_sizing``) for a cluster of ``threads`` task slots (an adaptive one's
    ``adapt_max`` workers when more), logged; unchanged when both are set."""
    config = run.ctx.config
    cluster = config.cluster
    if "auto" not in (cluster.infer_views_per_task, cluster.filter_views_per_task):
        return run
    width, height = run.scene.largest_view_size()
    pending = len(run.scene) - min(len(run.store.done_keys("infer")),
                                   len(run.store.done_keys("filter")))
    slots = max(threads, (cluster.adapt_max or 0) * cluster.threads_per_worker, 1)
    sizes = task_sizes(cluster.infer_views_per_task, cluster.filter_views_per_task,
                       run.view_seconds, width, height, config.filter.num_neighbors,
                       max(pending, 1), slots, cluster.task_target_s)
    log.info("tasks: %d views per infer task, %d per filter task (%s)", sizes.infer,
             sizes.filter, sizes.reason)
    cluster = replace(cluster, infer_views_per_task=sizes.infer,
                      filter_views_per_task=sizes.filter)
    ctx = replace(run.ctx, config=replace(config, cluster=cluster))
    return replace(run, ctx=ctx)


# --- executing phases ---------------------------------------------------------------------------
class _Phases:
    """Executes task lists on the client (or in process), records failures and statistics."""

    def __init__(self, run: PreparedRun, client, progress: bool):
        self.run, self.client, self.progress = run, client, progress
        self.reports: list[TaskReport] = []
        self.stats: dict[str, dict] = {}
        self.filtered: list[tuple] = []
        """``PlanContext.filtered``: what this run's filter tasks reported of their views."""
        self.started = time.time()
        self.task_log = _TaskLog(run_location(run.ctx.out))
        self.driver_s = DriverTimes()

    def _log_task(self, outcome: Outcome) -> None:
        """One line of ``OUT/tasks.jsonl`` per task that finished with a report, written as it
        finishes (``d2hc status`` takes the stages' rates from them while they run; the
        report's timeline)."""
        if outcome.report is not None:
            report = outcome.report   # its filtered rows are in the store: a short line
            line = {f.name: getattr(report, f.name) for f in fields(report)
                    if f.name != "filtered"}
            self.task_log.add(json.dumps({**line, "run_started_unix": self.started}))

    @property
    def computed_anything(self) -> bool:
        """Whether a stage (not a read-back check) computed a key in this run."""
        return any(entry["computed"] for stage, entry in self.stats.items()
                   if not stage.startswith("verify_"))

    def execute(self, tasks: Sequence, totals: dict[str, tuple[int, int]],
                here: bool = False) -> list[Outcome]:
        """Run ``tasks`` on the cluster (``here``, or without a client: in this process)."""
        if not tasks:
            return []
        started = time.time()
        bars = Progress(totals, self.progress, on_finished=self._log_task)
        try:
            if self.client is None or here:
                outcomes = run_in_process(tasks, bars)
            else:
                outcomes = run_on_dask(self.client, tasks, bars,
                                       retries=self.run.ctx.config.cluster.task_retries,
                                       timings=self.driver_s.seconds)
        finally:
            bars.close()
        try:
            with self.driver_s.timed("record"):
                for outcome in outcomes:
                    self._record(outcome)
        finally:
            self.task_log.flush()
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
            entry["computed"] += len(outcome.report.computed)
            entry["skipped"] += len(outcome.report.skipped)
            entry["task_s"] += outcome.report.seconds
            self.filtered.extend(outcome.report.filtered)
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


class _TaskLog:
    """``OUT/tasks.jsonl``: appended line by line in a local folder; on object storage, which has
    no append, the whole file is uploaded again after each phase (``flush``). A line lost to a
    full disk is only logged."""

    def __init__(self, location: RunLocation):
        self.location, self.lines = location, None

    def add(self, line: str) -> None:
        if not self.location.is_local:
            if self.lines is None:   # the lines of earlier runs are kept
                try:
                    self.lines = [self.location.read_text(TASK_LOG_FILE)]
                except FileNotFoundError:
                    self.lines = []
            self.lines.append(line + "\n")
            return
        try:
            with open(self.location.local_path(TASK_LOG_FILE), "a") as f:
                f.write(line + "\n")
        except OSError as exc:
            log.warning("could not append to %s: %s", TASK_LOG_FILE, exc)

    def flush(self) -> None:
        if self.lines is not None:
            self.location.write_text(TASK_LOG_FILE, "".join(self.lines))


def _location(out) -> RunLocation:
    """The run folder ``out`` checked before anything is written: a local folder
    (``pipeline.disk``), or a reachable bucket on object storage; ``RunFolderError`` (one
    line) when it cannot be used."""
    location = run_location(out)   # RunLocationError for a bad URL
    if location.is_local:
        refuse_url(out)
        check_run_folder(Path(out).resolve())
        return run_location(Path(out).resolve())
    location.check_reachable()
    return location


def _verify(phases: _Phases) -> None:
    """On a resume: every stage's ``verify`` drops its keys whose outputs are missing or
    damaged; the tasks some return (reading view chunks back) run here."""
    run = PlanContext(phases.run.store, phases.run.scene, phases.run.ctx, token=run_token())
    with phases.driver_s.timed("verify_plan"):
        tasks = [t for stage in phases.run.ctx.registry for t in stage.verify(run)]
    # a small read-back (what a run wrote in its last seconds) runs here, without waiting for
    # fresh workers to start and import the stages; a large one on the cluster
    with phases.driver_s.timed("verify"):
        outcomes = phases.execute(tasks, {}, here=read_back_here(tasks, phases.run.store))
    damaged = sorted({v for o in outcomes if o.report for v in o.report.failed})
    if damaged:
        log.warning("%d views had missing or corrupt chunks and are redone: %s", len(damaged),
                    damaged[:20])


def _graphs(registry: Registry) -> list[list[Stage]]:
    """The stages in run order, in groups planned into one graph: consecutive stages keyed by
    view (their keys are known before any of them runs); every other stage alone."""
    groups: list[list[Stage]] = []
    for stage in registry:
        if groups and stage.keyed_by == "view" and groups[-1][-1].keyed_by == "view":
            groups[-1].append(stage)
        else:
            groups.append([stage])
    return groups


def _run_stages(phases: _Phases, record_outcome) -> None:
    """The stages of the run's registry, in order: plan, clear what is downstream of a stage
    that computes, execute. ``record_outcome()`` is called before a stage that reads it."""
    prepared = phases.run
    registry, store = prepared.ctx.registry, prepared.store
    num_views = len(prepared.scene)
    for group in _graphs(registry):
        if any(stage.reads_outcome for stage in group):
            record_outcome()
        run = PlanContext(store, prepared.scene, prepared.ctx, token=run_token(),
                          computed_anything=phases.computed_anything,
                          filtered=phases.filtered)
        tasks: list[Task] = []
        for stage in group:
            run.batch = tasks
            with phases.driver_s.timed("plan"):
                planned = stage.plan(run)
                if planned:
                    _clear_downstream(store, registry, stage, planned, {s.name for s in group})
            tasks = tasks + planned
        if not tasks:
            continue
        tile_plan = run.tile_plan
        totals = {}
        for stage in group:
            keys = sum(len(t.items) for t in tasks if t.stage == stage.name)
            total = stage.total(num_views, tile_plan, store.config)
            if keys:
                totals[stage.name] = (0, keys) if total is None else (total - keys, total)
        phases.execute(tasks, totals)


def _clear_downstream(store: RunStore, registry: Registry, stage: Stage, planned: list[Task],
                      group: set[str]) -> None:
    """Before ``stage`` computes the keys of ``planned``: clear the stages downstream of it
    (``Registry.stale_after``), less those planned in the same graph."""
    stale = [name for name in registry.stale_after(stage.name) if name not in group]
    done = [name for name in stale if store.done_keys(name)]
    if done:
        keys = sum(len(t.items) for t in planned)
        log.info("%d %s keys are computed anew: %s will be redone", keys, stage.name,
                 ", ".join(done))
    store.clear(stale)


def _connect_early(config: RunConfig, client) -> clusters.BackgroundClient | None:
    """For an external scheduler (and no client given), the connection started now, on a
    thread, while the driver prepares the run: the workers import torch and the stages
    meanwhile instead of after it (at 10,000 views about 4 s of every task slot). None
    otherwise: a LocalCluster starts after the scene has been read, so that a refused scene
    is told at once, with no cluster to start and stop first."""
    if client is not None or config.cluster.scheduler_address in (None, "", SYNCHRONOUS):
        return None
    return clusters.BackgroundClient(config.cluster, config.model.torch_threads)


@contextlib.contextmanager
def _abandoned_on_error(connecting: clusters.BackgroundClient | None):
    """The early connection closed when the block raises (the run stops before using it)."""
    try:
        yield
    except BaseException:
        if connecting is not None:
            connecting.abandon()
        raise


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
    totals = stage_totals(ctx.registry, num_views, plan, store.config)
    stats = phases.stats if phases else {}
    stages = []
    for stage, done, failed, _ in store.summary():
        s = stats.get(stage, {})
        stages.append(StageStats(stage, done, totals[stage], failed, s.get("computed", 0),
                                 s.get("skipped", 0), s.get("wall_s", 0.0), s.get("task_s", 0.0)))
    complete = all(s.total is not None and s.done == s.total for s in stages)
    merge_record = store.done_record("merge", "run") if store.is_done("merge", "run") else None
    merge, location = ctx.config.merge, run_location(ctx.out)
    merged = merge.path("", merge.formats[0]).name if merge_record else None
    outputs = [str(o.path) for o in ctx.registry.outputs("", to_dict(ctx.config))]
    products = [_in_folder(location, name) for name in outputs if location.exists(name)]
    return RunSummary(out=location.folder, scene=Path(ctx.scene_path), num_views=num_views,
                      height=height, width=width, stages=tuple(stages),
                      num_tiles=0 if plan is None else len(plan.tiles),
                      num_points=int(merge_record["num_points"]) if merge_record else 0,
                      merged=merged and _in_folder(location, merged), complete=complete,
                      elapsed_s=elapsed_s, scheduler=scheduler,
                      failures=tuple(store.failures()),
                      reports=tuple(phases.reports) if phases else (),
                      products=tuple(products),
                      driver_s=phases.driver_s.rounded() if phases else {})


def _in_folder(location: RunLocation, name: str) -> Path | str:
    """File ``name`` of the run folder: a Path, or its URL on object storage."""
    return location.local_path(name) if location.is_local else location.display(name)


def run_pipeline(scene_path: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                 restart_from: str | None = None, client=None, progress: bool = False,
                 registry: Registry = REGISTRY) -> RunSummary:
    """Run (or continue) the stages of ``registry`` on ``scene_path`` into the folder ``out``.

    ``client``: an existing ``distributed.Client`` to use; None = what ``config.cluster`` says
    (a LocalCluster, a scheduler address, or ``synchronous``). Per-key failures are recorded
    and the run goes on; ``RunSummary.complete`` says whether every stage finished.
    """
    clock, started = time.perf_counter(), time.time()
    try:
        return _run_pipeline(scene_path, out, config, restart_from, client, progress, clock,
                             started, registry)
    except OSError as exc:
        if not is_disk_error(exc):
            raise
        needed = None
        try:
            shape = RunStore.open(out, registry).shape
            needed = run_bytes_estimate(*shape)
        except (OSError, ValueError):
            pass
        if not run_location(out).is_local:
            raise
        raise RunFolderError(disk_error_message(exc, Path(out).resolve(), needed)) from exc


def _run_pipeline(scene_path, out, config, restart_from, client, progress, clock, started,
                  registry) -> RunSummary:
    from pipeline.stages.worker import peak_rss_mb

    prepare_clock = time.perf_counter()
    connecting = _connect_early(config, client)
    with _abandoned_on_error(connecting):
        run = prepare_run(scene_path, out, config, restart_from, registry)
        prepare_s = time.perf_counter() - prepare_clock
        out = run_location(run.ctx.out)
        state = {"state": "running", "pid": os.getpid(), "host": socket.gethostname(),
                 "scene": run.ctx.scene_path, "started_unix": started,
                 "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started))}
        _write_run_state(out, state)
    phases, scheduler = None, ""
    try:
        with (connecting or _client_for(config, client)) as active:
            scheduler = clusters.describe_client(active)
            log.info("%s", scheduler)
            state["scheduler"] = scheduler
            state.update(clusters.task_slots(active))   # read by d2hc status's estimate
            _write_run_state(out, state)
            run = sized_tasks(run, state["threads"])
            if config.cluster.use_gpu and active is not None and not clusters.gpu_workers(active):
                log.warning("cluster.use_gpu: no worker has the resource GPU yet; infer tasks "
                            "wait for one (start workers with --resources GPU=1)")
            phases = _Phases(run, active, progress)
            phases.driver_s.seconds["prepare"] = prepare_s
            if run.resumed and config.cluster.verify_on_resume:
                _verify(phases)

            def record_outcome():
                # the report describes the finished run: its outcome is recorded before the
                # page is written (and again after, should the report itself fail)
                _record_outcome(state, summarize(run, phases, time.perf_counter() - clock,
                                                 scheduler), True, registry)
                _write_run_state(out, state)

            _run_stages(phases, record_outcome)
        summary = summarize(run, phases, time.perf_counter() - clock, scheduler)
        _record_outcome(state, summary, False, registry)
        return summary
    except BaseException as exc:
        stopped = isinstance(exc, (KeyboardInterrupt, SchedulerLost))   # resumable, not a fault
        state.update({"state": "stopped" if stopped else "failed", "finished_unix": time.time(),
                      "error": f"{type(exc).__name__}: {exc}"})
        raise
    finally:
        if phases is not None:
            state.update({"driver_s": phases.driver_s.rounded(),
                          "driver_peak_rss_mb": round(peak_rss_mb(), 1)})
        _write_run_state(out, state)


def _record_outcome(state: dict, summary: RunSummary, before_report: bool,
                    registry: Registry = REGISTRY) -> None:
    """``state`` (``OUT/run.json``) says how the run ended: complete when every stage is done
    (before the report: every stage but those that read the outcome, being written), else
    incomplete."""
    readers = {s.name for s in registry if s.reads_outcome}
    stages = [s for s in summary.stages if not (before_report and s.stage in readers)]
    complete = all(s.total is not None and s.done == s.total for s in stages)
    state.update({"state": "complete" if complete else "incomplete",
                  "finished_unix": time.time(),
                  "stage_wall_s": {s.stage: round(s.wall_s, 3) for s in summary.stages}})
