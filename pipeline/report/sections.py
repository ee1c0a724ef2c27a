"""The sections of the run report: each takes the opened run folder and the image writer and
returns its HTML body; a section whose input is missing says so in one line.

Order on the page (``SECTIONS``): products, orthophoto, DSM hillshade, coverage, filter, depth
and probability previews, stages, worker utilisation, quality, structure from motion (a
``d2hc sfm`` workspace), failures. The header above them
is ``header``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.io.atomic import write_bytes_atomic
from pipeline.report import figures
from pipeline.report.html import (Markup, details, duration, esc, image, missing, number,
                                  para, pre, size, table)
from pipeline.report.inputs import (MAX_FILTER_VIEWS, TaskRecord, coverage_stats, evenly_spaced,
                                    filter_kept_shares, products, read_json, stage_task_totals,
                                    view_label, worker_use)
from pipeline.run_folder import (CONFIG_FILE, COVERAGE_FILE, DSM_PREVIEW, EVAL_FILE,
                                 ORTHO_PREVIEW, TASK_LOG_FILE)

MAX_PREVIEW_VIEWS = 4
MAX_FAILURES = 20
IMAGE_WIDTH_PX = 1600
"""Orthophoto and hillshade previews wider than this are shown downsized (linked to the file)."""
MAX_CONFIG_BYTES = 256 * 1024
"""A config.yaml up to this size is shown inline (collapsed); a larger one by its path."""
MAX_TIEPOINT_VIEWS = 200
"""The tie-point evaluation's per-view table shows at most this many views."""


@dataclass(frozen=True, eq=False)
class RunFolder:
    """What the report reads once: the folder, run.json (or why not), the store (None when there
    is none), its status (``pipeline.run_status.RunStatus``, or why not), and the task
    records of the folder's latest run (None: no tasks.jsonl). ``registry``: the run's stages
    (``pipeline.stages.spec.Registry``)."""

    out: Path
    registry: object
    state: dict | None
    state_error: str | None
    store: object | None
    status: object | None
    status_error: str | None
    tasks: list[TaskRecord] | None
    earlier_runs: int
    bad_task_lines: int


class Images:
    """Writes the report's PNGs into ``OUT/report_files`` (each atomically) and remembers them."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.names: list[str] = []

    def add(self, name: str, data: bytes) -> str:
        """Write ``name``; returns its path relative to the page."""
        self.folder.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(self.folder / name, data)
        self.names.append(name)
        return f"{self.folder.name}/{name}"


def _utc(unix: float | None) -> str:
    if unix is None:
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(unix)))


# --- header -------------------------------------------------------------------------------------
def header(run: RunFolder) -> Markup:
    """Title and the run's facts: scene, state, times, scheduler, size, config."""
    state = run.state or {}
    scene = state.get("scene")
    status = run.status
    label = status.state if status is not None else state.get("state", "unknown")
    elapsed = status.elapsed_s if status is not None else None
    if elapsed is None and state.get("started_unix") is not None and state.get("finished_unix"):
        elapsed = float(state["finished_unix"]) - float(state["started_unix"])
    rows = [("run folder", str(run.out)), ("scene", scene or "-"), ("state", label)]
    if state.get("error"):
        rows.append(("error", state["error"]))
    if run.state_error:
        rows.append(("run.json", run.state_error))
    elif run.state is None:
        rows.append(("run.json", "not found (no run has written its state here)"))
    if run.status_error:
        rows.append(("status", f"unknown: {run.status_error}"))
    rows += [("started", _utc(state.get("started_unix"))),
             ("finished", _utc(state.get("finished_unix"))),
             ("elapsed", duration(elapsed) + (" (so far)" if label == "running" else "")),
             ("scheduler", state.get("scheduler") or "-")]
    if run.store is not None:
        v, h, w = run.store.shape
        rows.append(("views", f"{v} of {w} x {h} px (W x H)"))
    rows.append(("report written", _utc(time.time())))
    return (Markup("<header><h1>") + esc(page_title(run)) + Markup("</h1>")
            + table(None, rows, numeric_from=2) + _config(run.out) + Markup("</header>"))


def page_title(run: RunFolder) -> str:
    """"d2hc run report: <scene folder name>" (the run folder's name before run.json exists)."""
    scene = (run.state or {}).get("scene")
    return f"d2hc run report: {Path(scene).name if scene else run.out.name}"


def _config(out: Path) -> Markup:
    path = out / CONFIG_FILE
    if not path.is_file():
        return missing(f"{CONFIG_FILE} not found: the resolved config is not known.")
    if path.stat().st_size > MAX_CONFIG_BYTES:
        return para("Resolved config: ", Markup(f'<a href="{CONFIG_FILE}">{CONFIG_FILE}</a>'))
    return details(f"Resolved config ({CONFIG_FILE})", pre(path.read_text(errors="replace")))


# --- products and images ------------------------------------------------------------------------
def products_section(run: RunFolder, images: Images) -> Markup:
    """Product files present with sizes and point counts; the absent ones named in a line."""
    config = run.store.config if run.store is not None else {}
    items = products(run.out, config, run.registry, run.store)
    present = [p for p in items if p.size_bytes is not None]
    absent = [p.name for p in items if p.size_bytes is None]
    body = Markup()
    if present:
        body += table(("file", "what", "size", "points"),
                      [(Markup(f'<a href="{esc(p.name)}">{esc(p.name)}</a>'), p.what,
                        size(p.size_bytes), p.num_points) for p in present], numeric_from=2)
    else:
        body += missing("No product has been written yet.")
    if absent:
        body += missing(f"Not produced (yet): {', '.join(absent)}.")
    return body


def _stage_off(run: RunFolder, stage: str) -> str | None:
    """"dsm.enabled is false" when the run's config turns ``stage`` (or the DSM it needs) off."""
    config = run.store.config if run.store is not None else {}
    for section in ("dsm",) if stage == "dsm" else ("dsm", "ortho"):
        if (config.get(section) or {}).get("enabled", True) is False:
            return f"{section}.enabled is false"
    return None


def _absent(run: RunFolder, what: str, name: str, stage: str) -> Markup:
    off = _stage_off(run, stage)
    why = f"the run's config turns it off ({off})" if off else f"the {stage} stage has not run"
    return missing(f"No {what}: {name} does not exist ({why}).")


def _preview(run: RunFolder, images: Images, name: str, what: str, stage: str) -> Markup:
    path = run.out / name
    if not path.is_file():
        return _absent(run, what, name, stage)
    try:
        data = figures.downsized_png(path, IMAGE_WIDTH_PX)
    except ValueError as exc:
        return missing(f"No {what}: {exc}.")
    return image(images.add(name, data), what, link=name)


def ortho_section(run: RunFolder, images: Images) -> Markup:
    return _preview(run, images, ORTHO_PREVIEW, "orthophoto preview", "ortho")


def dsm_section(run: RunFolder, images: Images) -> Markup:
    return _preview(run, images, DSM_PREVIEW, "DSM hillshade", "dsm")


def coverage_section(run: RunFolder, images: Images) -> Markup:
    """Views per orthophoto cell as a map, with the covered share and median / most views."""
    path = run.out / COVERAGE_FILE
    if not path.is_file():
        return _absent(run, "coverage map", COVERAGE_FILE, "ortho")
    coverage = np.load(path, mmap_mode="r")
    stats = coverage_stats(coverage)
    src = images.add("coverage.png", figures.coverage_map(coverage, stats.max_views))
    median = "-" if stats.median_views is None else number(stats.median_views)
    return (image(src, "views per orthophoto cell")
            + para(f"{100 * stats.covered_share:.1f}% of {stats.cells:,} cells "
                   f"({coverage.shape[1]} x {coverage.shape[0]}) are seen by at least one view; "
                   f"covered cells are seen by {median} views (median), at most "
                   f"{stats.max_views}."))


# --- per-view results ---------------------------------------------------------------------------
def filter_section(run: RunFolder, images: Images) -> Markup:
    """Share of each filtered view's pixels the filter kept: chart and min / median / max."""
    if run.store is None:
        return missing("No filter results: the run folder has no store.zarr.")
    done = run.store.done_keys("filter")
    if not done:
        return missing("No filter results: no view has been filtered yet.")
    sample = evenly_spaced(done, MAX_FILTER_VIEWS)
    views, shares, errors = filter_kept_shares(run.store, sample)
    body = Markup()
    if len(views):
        # a label reads the view's done marker: only those the chart or the text shows
        labels = ([view_label(run.store, "filter", v) for v in views] if len(views) <= 40
                  else None)
        body += image(images.add("filter_kept.png", figures.kept_share_chart(shares, labels)),
                      "share of pixels kept per view")
        lo, hi = int(np.argmin(shares)), int(np.argmax(shares))
        if labels is None:
            labels = {i: view_label(run.store, "filter", views[i]) for i in (lo, hi)}
        scope = (f"{len(views)} filtered views" if len(sample) == len(done)
                 else f"{len(views)} of {len(done)} filtered views (evenly spaced)")
        body += para(f"Pixels kept by the filter over {scope} of {run.store.shape[0]}: "
                     f"min {100 * shares[lo]:.1f}% ({labels[lo]}), median "
                     f"{100 * float(np.median(shares)):.1f}%, max {100 * shares[hi]:.1f}% "
                     f"({labels[hi]}).")
    for error in errors[:5]:
        body += missing(f"Unreadable mask: {error}")
    if len(errors) > 5:
        body += missing(f"... and {len(errors) - 5} more unreadable masks.")
    return body


def previews_section(run: RunFolder, images: Images) -> Markup:
    """Depth (colour) and probability (gray) of up to ``MAX_PREVIEW_VIEWS`` evenly spaced
    inferred views."""
    from pipeline.store import CorruptChunkError

    if run.store is None:
        return missing("No depth maps: the run folder has no store.zarr.")
    done = run.store.done_keys("infer")
    if not done:
        return missing("No depth maps: no view has been inferred yet.")
    body = Markup()
    for v in evenly_spaced(done, MAX_PREVIEW_VIEWS):
        label = view_label(run.store, "infer", v)
        try:
            depth, prob = run.store.read("depth", v), run.store.read("prob", v)
        except CorruptChunkError as exc:
            body += missing(f"{label}: {exc}")
            continue
        title = f"{label} (view {v})"
        src = images.add(f"view_{v:06d}.png", figures.depth_prob_preview(depth, prob, title))
        body += image(src, f"depth and probability of {title}")
    return body


# --- stages and workers -------------------------------------------------------------------------
def stages_section(run: RunFolder, images: Images) -> Markup:
    """Per stage: keys done / total and failed (store), wall seconds (run.json), and the task
    count, seconds, keys computed / skipped / failed and peak memory (tasks.jsonl)."""
    totals = stage_task_totals(run.tasks or [])
    walls = (run.state or {}).get("stage_wall_s") or {}
    store_rows = {s.stage: s for s in run.status.stages} if run.status is not None else {}
    names = list(store_rows) + [s for s in list(walls) + list(totals) if s not in store_rows]
    names = list(dict.fromkeys(names))
    if not names:
        return missing("No stage has run: the folder has no store and no task records.")
    rows = []
    for name in names:
        s, t = store_rows.get(name), totals.get(name)
        rows.append((name, s.done if s else None, None if s is None else s.total,
                     s.failed if s else None, walls.get(name),
                     t.tasks if t else None, t.seconds if t else None,
                     t.computed if t else None, t.skipped if t else None,
                     t.failed if t else None, t.peak_rss_mb if t else None))
    body = table(("stage", "done", "total", "failed", "wall s", "tasks", "task s", "computed",
                  "skipped", "task failures", "peak RSS MiB"), rows)
    body += para("done / total / failed: keys in the store; wall s: the last run's time per "
                 "stage (run.json); the task columns: this run's tasks (tasks.jsonl).")
    if not walls:
        body += missing("No wall times: run.json has no stage_wall_s (the run has not finished).")
    body += _task_file_notes(run)
    return body


def _task_file_notes(run: RunFolder) -> Markup:
    if run.tasks is None:
        return missing(f"No task records: {TASK_LOG_FILE} does not exist; task counts and times "
                       "are not available.")
    body = Markup()
    if not run.tasks:
        body += missing(f"{TASK_LOG_FILE} holds no task of this run yet.")
    if run.earlier_runs:
        body += para(f"{TASK_LOG_FILE} also holds the tasks of {run.earlier_runs} earlier run(s) "
                     "of this folder; only this run's are shown.")
    if run.bad_task_lines:
        body += missing(f"{run.bad_task_lines} unreadable line(s) of {TASK_LOG_FILE} skipped.")
    return body


def workers_section(run: RunFolder, images: Images) -> Markup:
    """A Gantt chart of the tasks per worker, coloured by stage, and each worker's busy share."""
    if not run.tasks:
        what = "does not exist" if run.tasks is None else "holds no task of this run yet"
        return missing(f"No worker utilisation: {TASK_LOG_FILE} {what}.")
    use = worker_use(run.tasks)
    stages = list(dict.fromkeys(r.stage for r in run.tasks))
    src = images.add("workers.png", figures.worker_gantt(run.tasks, use, stages))
    span = max(r.finished for r in run.tasks) - min(r.started for r in run.tasks)
    overall = sum(u.busy_s for u in use) / (span * len(use)) if span > 0 else 1.0
    return (image(src, "tasks per worker over time")
            + para(f"{len(run.tasks)} tasks on {len(use)} worker(s) over {duration(span)}; "
                   f"workers were busy {100 * overall:.0f}% of that time on average.")
            + table(("worker", "tasks", "busy s", "busy share"),
                    [(u.worker, u.tasks, u.busy_s, f"{100 * u.share:.1f}%") for u in use]))


# --- quality and failures -----------------------------------------------------------------------
def _scalars(data: dict) -> list[tuple[str, object]]:
    rows = []
    for key, value in data.items():
        if isinstance(value, (dict, list)):
            value = json.dumps(value)
            value = value if len(value) <= 120 else value[:117] + "..."
        rows.append((key, value))
    return rows


def _cloud_table(cloud: dict) -> Markup:
    per_tau = cloud.get("per_tau")
    if isinstance(per_tau, list):
        rows = [(r.get("tau"), r.get("precision"), r.get("recall"), r.get("f_score"))
                for r in per_tau if isinstance(r, dict)]
        rest = {k: v for k, v in cloud.items() if k != "per_tau"}
    elif isinstance(cloud.get("taus"), list):
        columns = [cloud.get(k) or [] for k in ("precision", "recall", "f_score")]
        rows = [(tau, *(c[i] if i < len(c) else None for c in columns))
                for i, tau in enumerate(cloud["taus"])]
        rest = {k: v for k, v in cloud.items() if k not in ("taus", "precision", "recall",
                                                             "f_score")}
    else:
        return table(("metric", "value"), _scalars(cloud))
    return (table(("tau", "precision", "recall", "F-score"), rows, numeric_from=0)
            + (table(("metric", "value"), _scalars(rest)) if rest else Markup()))


_TIEPOINT_ROWS = {"depth": "depth", "filtered_depth": "filtered depth",
                  "plane": "plane fitted to the tie points (oracle)"}
_TIEPOINT_COLUMNS = {**_TIEPOINT_ROWS, "plane": "plane (oracle)"}


def _pct(value) -> str | None:
    """A share as "12.3%"; None (shown "-") when it is not a number or NaN."""
    if not isinstance(value, (int, float)) or value != value:
        return None
    return f"{100 * value:.1f}%"


def _tiepoint_tables(part: dict) -> Markup:
    """``d2hc eval --tiepoints``' result: the pooled shares per map and the oracle, the inputs,
    and a collapsed per-view table (the first ``MAX_TIEPOINT_VIEWS`` views)."""
    overall, per_view = part.get("overall"), part.get("per_view")
    thresholds = part.get("thresholds")
    if not (isinstance(overall, dict) and isinstance(thresholds, list) and thresholds):
        return table(("metric", "value"), _scalars(part))
    pcts = [f"{t * 100:g}" for t in thresholds]

    def rows_of(summaries: dict, suffix: str = "") -> list:
        return [(_TIEPOINT_ROWS.get(name, name) + suffix, s.get("num_points"),
                 _pct(s.get("share_with_depth")), *(_pct(s.get(f"within_{p}pct")) for p in pcts),
                 _pct(s.get(f"over_{pcts[-1]}pct")), s.get("median_rel_error"))
                for name, s in summaries.items() if isinstance(s, dict)]

    rows = rows_of(overall)
    noise = part.get("tie_point_noise")
    noise = noise if isinstance(noise, dict) else {}
    if isinstance(noise.get("exact_maps"), dict):
        rows.append(("an exact depth map (the tie points' own error)", None, None,
                     *(_pct(noise["exact_maps"].get(f"within_{p}pct")) for p in pcts), None,
                     None))
    limit = noise.get("precise_rel_sigma")
    if isinstance(noise.get("precise"), dict) and isinstance(limit, (int, float)):
        rows += rows_of(noise["precise"], f", precise tie points (own depth sd <= {100 * limit:g}%)")
    body = table(("", "points", "with depth", *(f"within {p}%" for p in pcts),
                  f"over {pcts[-1]}%", "median rel. error"), rows)
    body += para("Relative depth error |d - d_tie| / d_tie at the pixels of the SfM tie points "
                 f"(seen by {part.get('min_track_length')} or more images; no ground truth). "
                 "The plane fitted to each view's own tie points scores what a flat field would: "
                 "a depth map is only as good as its margin over it. The filtered depth's "
                 '"with depth" is the share of tie points the filter kept. Tie points have '
                 "errors of their own (from their triangulation, with the image noise of the "
                 "model's residuals): the exact-map row is what depth maps without any error "
                 "would score, and the precise rows score only the tie points whose own depth "
                 "is that precise.")
    body += table(("metric", "value"), _scalars(
        {k: v for k, v in part.items()
         if k not in ("overall", "per_view", "thresholds", "tie_point_noise")}
        | {k: v for k, v in noise.items() if k in ("sigma_px", "median_rel_depth_sigma")}))
    if isinstance(per_view, list) and per_view:
        shown = [e for e in per_view[:MAX_TIEPOINT_VIEWS] if isinstance(e, dict)]
        names = list(overall)
        view_rows = [(e.get("name"), e.get("num_observed"),
                      *(_pct((e.get(n) or {}).get(f"within_{pcts[-1]}pct")) for n in names),
                      _pct((e.get("filtered_depth") or {}).get("share_with_depth")))
                     for e in shown]
        more = (f" (the first {len(shown)} of {len(per_view)})" if len(per_view) > len(shown)
                else "")
        body += details(f"Per view{more}", table(
            ("view", "tie points", *(f"{_TIEPOINT_COLUMNS.get(n, n)} within {pcts[-1]}%"
                                     for n in names), "kept by the filter"), view_rows))
    return body


def quality_section(run: RunFolder, images: Images) -> Markup:
    """The parts of eval.json as tables: cloud (per tau and overall), DSM, orthophoto, and the
    depth maps against the SfM tie points when evaluated."""
    data = read_json(run.out / EVAL_FILE)
    if data is None:
        return missing(f"No quality figures: {EVAL_FILE} does not exist (no ground truth was "
                       "evaluated).")
    titles = {"cloud": "Point cloud", "dsm": "DSM", "ortho": "Orthophoto"}
    shown = {**titles, "tiepoints": "Depth maps against SfM tie points"}
    body = Markup()
    for key in list(shown) + [k for k in data if k not in shown]:
        if key not in data:
            continue
        part = data[key]
        body += Markup("<h3>") + esc(shown.get(key, key)) + Markup("</h3>")
        if not isinstance(part, dict):
            body += para(json.dumps(part))
        elif key == "cloud":
            body += _cloud_table(part)
        elif key == "tiepoints":
            body += _tiepoint_tables(part)
        else:
            body += table(("metric", "value"), _scalars(part))
    absent = [titles[k] for k in titles if k not in data]
    if absent:
        body += missing(f"Not evaluated: {', '.join(absent)}.")
    return body


def sfm_section(run: RunFolder, images: Images) -> Markup:
    """What ``d2hc sfm`` made of the photos, when the scene is its workspace: registered photos,
    errors, cameras, GPS residuals, the photos left out and a map of the camera positions."""
    from pipeline.sfm.workspace import SUMMARY_FILE

    scene = (run.state or {}).get("scene")
    path = Path(scene) / SUMMARY_FILE if scene else None
    if path is None or not path.is_file():
        return missing("No SfM summary: the scene's cameras did not come from d2hc sfm.")
    try:
        summary = json.loads(path.read_text())
    except ValueError as exc:
        return missing(f"{path} is unreadable ({exc}).")
    registered, total = len(summary.get("registered", [])), summary.get("photos", 0)
    rows = [("photos registered", f"{registered} of {total}"),
            ("points", summary.get("points")),
            ("mean reprojection error (px)", summary.get("mean_reprojection_error_px")),
            ("mean track length", summary.get("mean_track_length")),
            ("matching", summary.get("matcher"))]
    lens = summary.get("lens_refinement")
    if lens:
        rows.append(("lens refinement", ("kept: " if lens["kept"] else "not kept: ")
                     + lens["reason"]))
    georef = summary.get("georeference")
    if georef:
        r = georef["gps_residuals"]
        rows += [("CRS", f"{georef['crs']} (model + {georef['offset_m']})"),
                 ("GPS residual, horizontal RMS (m)", r["rms_horizontal_m"]),
                 ("GPS residual, vertical RMS (m)", r["rms_vertical_m"]),
                 ("CE90 / LE90 (m)", f"{r['ce90_m']:.2f} / {r['le90_m']:.2f}"),
                 ("GPS fixes' lag behind the shutter (s)", georef.get("gps_lag_s", 0.0))]
    else:
        rows.append(("CRS", "none: the model is in its own frame (no GPS)"))
    body = table(None, rows)
    body += table(("camera", "model", "size", "photos", "parameters"),
                  [(c["camera_id"], c["model"], f"{c['width']}x{c['height']}", c["photos"],
                    ", ".join(f"{x:.4g}" for x in c["params"]))
                   for c in summary.get("cameras", [])], numeric_from=3)
    left = {**summary.get("skipped", {}), **summary.get("left_out", {})}
    if left:
        body += details(f"{len(left)} photos left out",
                        table(("photo", "why"), sorted(left.items()), numeric_from=2))
    try:
        body += image(images.add("sfm_cameras.png", _camera_map(Path(scene), georef)),
                      "camera positions")
    except (OSError, ValueError) as exc:
        body += missing(f"No camera map ({exc}).")
    return body


def _camera_map(workspace: Path, georef: dict | None) -> bytes:
    """The camera map from the positions ``d2hc sfm`` recorded (model coordinates, less the
    offset); the model's camera centres when the workspace has no georeference."""
    positions = (georef or {}).get("positions_m")
    if positions:
        names = sorted(positions)
        centres = np.array([positions[n]["camera"] for n in names])[:, :2]
        gps = np.array([positions[n]["gps"] for n in names])[:, :2]
        return figures.camera_map(centres, gps, "m, less the offset")
    from pipeline.pycolmap_import import pycolmap
    from pipeline.sfm.workspace import MODEL_DIR

    rec = pycolmap.Reconstruction(str(workspace / MODEL_DIR))
    images = sorted((img for img in rec.images.values() if img.has_pose), key=lambda i: i.name)
    centres = np.array([img.projection_center() for img in images])[:, :2]
    return figures.camera_map(centres, None, "model units")


def failures_section(run: RunFolder, images: Images) -> Markup:
    """The store's failure records (the first ``MAX_FAILURES``)."""
    if run.store is None:
        return missing("No failure records: the run folder has no store.zarr.")
    failures = run.store.failures()
    if not failures:
        return para("No failures recorded.")
    body = table(("stage", "key", "view", "error", "time", "worker"),
                 [(f.stage, str(f.key), f.label or "", f.error, f.time_utc, f"{f.host}:{f.pid}")
                  for f in failures[:MAX_FAILURES]], numeric_from=6)
    if len(failures) > MAX_FAILURES:
        body += para(f"... and {len(failures) - MAX_FAILURES} more (d2hc status lists them).")
    return body


Section = Callable[[RunFolder, Images], Markup]
SECTIONS: tuple[tuple[str, str, Section], ...] = (
    ("products", "Products", products_section),
    ("ortho", "Orthophoto", ortho_section),
    ("dsm", "DSM hillshade", dsm_section),
    ("coverage", "Coverage", coverage_section),
    ("filter", "Filter", filter_section),
    ("views", "Depth and probability", previews_section),
    ("stages", "Stages", stages_section),
    ("workers", "Worker utilisation", workers_section),
    ("quality", "Quality", quality_section),
    ("sfm", "Structure from motion", sfm_section),
    ("failures", "Failures", failures_section),
)
"""(anchor, title, builder) of each section, in page order."""

__all__ = ["Images", "RunFolder", "SECTIONS", "header", "page_title"]
