"""``d2hc sfm``: photos to a georeferenced COLMAP workspace with pycolmap.

Steps, each skipped on a rerun when its output is complete (``workspace`` names the files):

1. copies: each usable photo upright (EXIF orientation applied) at ``max_size_px``, EXIF kept;
2. features: SIFT per camera group (one camera per make + model + size + focal);
3. matching: exhaustive up to ``exhaustive_max_photos``, else spatial by GPS (sequential
   without GPS);
4. mapping: incremental (or global) mapping; the largest model is kept and every photo left out
   is named with the reason;
5. lens: the kept model's cameras widened to a fuller lens model (OPENCV) and refined with the
   principal point in a final bundle adjustment, kept when plausible (``pipeline.sfm.lens``);
6. georeference: from the photos' GPS in their UTM zone, less a whole-kilometre offset: the
   model's up (the normal of the plane a level flight keeps most camera centres in,
   ``pipeline.georef.flight_plane_up``; else minus the mean viewing direction, which an
   airframe's pitch tilts by a few degrees) turned to +Z, then scale, heading and shift
   fitted robustly to the horizontal GPS positions and the height shift to their altitudes
   (``pipeline.georef.fit_ground_similarity``: a 3D fit to consumer-GPS altitudes tilts small
   blocks), each fix to where the camera was when it was taken where the fixes lag the
   shutter (``pipeline.georef.estimate_gps_lag``, from the EXIF capture times); the residuals
   are reported (RMS, CE90, LE90). Without GPS the model stays in its own frame.

Steps 1-3 run in this process (``pipeline.sfm.steps``) or as Dask tasks per batch
(``pipeline.sfm.parallel``), as ``SfmOptions.parallel`` says (``uses_dask``).

Convention: see ``pipeline.sfm.workspace`` (model + offset = CRS coordinates).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.georef import (GPS_LAG_MIN_PHOTOS, estimate_gps_lag, fit_ground_similarity,
                             flight_plane_up, kilometre_offset, lonlat_to_crs,
                             position_residuals, track_at, utm_crs)
from pipeline.io.atomic import atomic_folder, write_text_atomic
from pipeline.pycolmap_import import pycolmap
from pipeline.sfm.lens import refine_lens
from pipeline.sfm.options import SfmOptions
from pipeline.sfm.parallel import BATCHES_DIR
from pipeline.sfm.photos import PhotoFolder, scan_photos
from pipeline.sfm.steps import choose_matcher, extract_features, match, write_copies
from pipeline.sfm.workspace import (DATABASE_FILE, IMAGES_DIR, MAPPING_DIR, MODEL_DIR,
                                    SUMMARY_FILE)
from tiling.ground import estimate_up

if TYPE_CHECKING:
    from pipeline.config import ClusterSection

log = logging.getLogger("d2hc.sfm")


@dataclass
class SfmResult:
    """What ``run_sfm`` did (also written to ``WORKSPACE/d2hc_sfm.json``)."""

    workspace: str
    photos: int
    registered: list[str]
    left_out: dict[str, str]
    skipped: dict[str, str]
    cameras: list[dict]
    points: int
    mean_reprojection_error_px: float
    mean_track_length: float
    matcher: str
    georeference: dict | None
    lens_refinement: dict | None = None
    """``pipeline.sfm.lens.LensRefinement`` as a dict; None when not asked for."""
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    reused: bool = False
    """True when an earlier run's model was kept (same photos and options): nothing redone."""


def map_models(workspace: Path, options: SfmOptions) -> dict[int, "pycolmap.Reconstruction"]:
    """Every model the mapper makes, also written to ``WORKSPACE/mapping/<k>/``."""
    out = workspace / MAPPING_DIR
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if options.mapper == "global":
        glob = pycolmap.GlobalPipelineOptions()
        glob.random_seed = options.random_seed
        return pycolmap.global_mapping(workspace / DATABASE_FILE, workspace / IMAGES_DIR, out,
                                       options=glob)
    incremental = pycolmap.IncrementalPipelineOptions()
    incremental.num_threads = options.num_threads
    incremental.random_seed = options.random_seed
    return pycolmap.incremental_mapping(workspace / DATABASE_FILE, workspace / IMAGES_DIR, out,
                                        options=incremental)


def georeference(rec: "pycolmap.Reconstruction", photos: PhotoFolder,
                 options: SfmOptions) -> tuple[dict | None, list[str]]:
    """Move ``rec`` (in place) into the UTM zone of its photos' GPS, less a whole-kilometre
    offset: (the georeference record, warnings); (None, warnings) when it cannot be done."""
    by_name = {p.name: p for p in photos.photos}
    images = [img for img in rec.images.values() if img.has_pose]
    located = [(img, by_name[img.name]) for img in images
               if img.name in by_name and by_name[img.name].has_gps
               and by_name[img.name].alt_m is not None]
    if len(located) < 3:
        return None, [f"{photos.root}: {len(located)} registered photos have GPS (3 needed); the "
                      "model stays in its own frame and the products in a local ground frame"]
    lon = np.array([p.lon_deg for _, p in located])
    lat = np.array([p.lat_deg for _, p in located])
    crs = utm_crs(float(np.median(lon)), float(np.median(lat)))
    gps = lonlat_to_crs(lon, lat, np.array([p.alt_m for _, p in located]), crs)
    offset = kilometre_offset(gps)
    cams = np.tile(np.eye(4), (len(located), 1, 1))
    for k, (img, _) in enumerate(located):
        cams[k, :3, :4] = img.cam_from_world().matrix()
    centres = np.array([img.projection_center() for img, _ in located])
    up = estimate_up(cams, "view_direction")      # drone photos look down
    level = flight_plane_up(centres, up)          # ... and fly level: the better vertical
    if level is None:
        up_from = "the cameras' mean viewing direction (no level flight plane)"
    else:
        tilt = float(np.degrees(np.arccos(np.clip(level[0] @ up, -1.0, 1.0))))
        up, up_from = level[0], (f"the flight plane ({int(level[1].sum())} of {len(located)} "
                                 f"cameras; {tilt:.1f} degrees from the mean viewing direction)")
    log.info("georeference: up from %s", up_from)
    at_fixes, lag_s = _where_fixed(centres, up, gps - offset, [p.taken_s for _, p in located],
                                   options)
    scale, R, t, inliers = fit_ground_similarity(at_fixes, up, gps - offset,
                                                 options.gps_accuracy_m)
    if inliers.sum() < 3:
        return None, [f"{photos.root}: fewer than 3 camera centres fit the GPS positions within "
                      f"{options.gps_accuracy_m:g} m (sfm gps_accuracy_m); the model stays in its "
                      "own frame"]
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    centres = np.array([rec.images[img.image_id].projection_center() for img, _ in located])
    fitted = scale * at_fixes @ R.T + t   # where the camera was at each fix (the centres: no lag)
    residuals = position_residuals(fitted, gps - offset)
    residuals["inliers"] = int(inliers.sum())
    record = {"crs": crs, "offset_m": offset.tolist(), "scale": float(scale), "up_from": up_from,
              "gps_lag_s": lag_s, "gps_residuals": residuals,
              "positions_m": {img.name: {"camera": c.tolist(), "gps": g.tolist()}
                              for (img, _), c, g in zip(located, centres, gps - offset)},
              "per_photo_m": {img.name: float(np.hypot(*(f - g)[:2]))
                              for (img, _), f, g in zip(located, fitted, gps - offset)}}
    warnings = []
    if residuals["rms_horizontal_m"] > 2 * options.gps_accuracy_m:
        warnings.append(f"camera centres are {residuals['rms_horizontal_m']:.1f} m RMS from the "
                        "GPS positions (horizontal): check the GPS or the model")
    return record, warnings


def _where_fixed(centres: np.ndarray, up: np.ndarray, gps: np.ndarray, taken_s: list,
                 options: SfmOptions) -> tuple[np.ndarray, float]:
    """(N, 3) the model's camera track where each GPS fix was taken, and the lag of the fixes
    behind the shutter (``pipeline.georef.estimate_gps_lag``): ``centres`` and 0 without a
    capture time for every photo, with fewer than ``GPS_LAG_MIN_PHOTOS``, or without a lag."""
    if len(gps) < GPS_LAG_MIN_PHOTOS or any(t is None for t in taken_s):
        return centres, 0.0
    times = np.asarray(taken_s, np.float64)
    lag, without, with_lag = estimate_gps_lag(centres, up, gps, times, options.gps_accuracy_m)
    if lag == 0.0:
        return centres, 0.0
    log.info("georeference: the GPS fixes lag the shutter by %.2f s (the fit's cost %.0f -> "
             "%.0f): each is fitted to where the camera was then", lag, without, with_lag)
    return track_at(times, centres, times - lag), lag


def _left_out(photos: PhotoFolder, models: dict, kept: int) -> dict[str, str]:
    """photo name -> why it is not in the kept model."""
    reasons = {}
    registered = {img.name for img in models[kept].images.values() if img.has_pose}
    for k, rec in models.items():
        if k == kept:
            continue
        for img in rec.images.values():
            if img.has_pose and img.name not in registered:
                reasons[img.name] = (f"in a separate model of {rec.num_reg_images()} photos "
                                     "(a disjoint flight, or too little overlap to join)")
    for photo in photos.photos:
        if photo.name not in registered and photo.name not in reasons:
            reasons[photo.name] = "not registered (too little overlap or too few matches)"
    return reasons


def _describe(rec: "pycolmap.Reconstruction") -> list[dict]:
    return [{"camera_id": int(cam_id), "model": cam.model.name, "width": int(cam.width),
             "height": int(cam.height), "params": [float(x) for x in cam.params],
             "photos": sum(1 for img in rec.images.values()
                           if img.has_pose and img.camera_id == cam_id)}
            for cam_id, cam in sorted(rec.cameras.items())]


# --- the command ----------------------------------------------------------------------------------
def _default_cluster() -> "ClusterSection":
    from pipeline.config import ClusterSection

    return ClusterSection()


def uses_dask(options: SfmOptions, cluster: "ClusterSection | None") -> bool:
    """Whether copies, features and matching run as Dask tasks: ``options.parallel``; auto
    (the reason: ``SfmOptions.parallel``) only on the cluster of a scheduler address."""
    from pipeline.cluster_sizing import SYNCHRONOUS

    if options.parallel != "auto":
        return options.parallel == "dask"
    address = cluster.scheduler_address if cluster is not None else None
    return bool(address) and address != SYNCHRONOUS


def _dask_steps(stack: contextlib.ExitStack, photos: PhotoFolder, workspace: Path, matcher: str,
                options: SfmOptions, client_cm, seconds: dict) -> list:
    """The steps of the Dask path, on the client that the context manager ``client_cm`` gives
    (``stack`` closes it; its start-up time goes into ``seconds['cluster']``)."""
    from pipeline.sfm.parallel import features_on_cluster, match_on_cluster

    started = time.perf_counter()
    client = stack.enter_context(client_cm)
    seconds["cluster"] = round(time.perf_counter() - started, 2)
    where = "this process" if client is None else \
        f"{client.scheduler.address}, {len(client.scheduler_info().get('workers', {}))} workers"
    log.info("sfm: copies, features and matching as Dask tasks (%s)", where)
    return [("copies+features", lambda: features_on_cluster(client, photos, workspace, options)),
            ("matching", lambda: match_on_cluster(client, workspace, matcher, options))]


def run_sfm(photo_dir: str | os.PathLike, workspace: str | os.PathLike,
            options: SfmOptions = SfmOptions(), progress: bool = False,
            cluster: "ClusterSection | None" = None, open_client=None) -> SfmResult:
    """Photos in ``photo_dir`` -> a COLMAP workspace in ``workspace`` (see the module docstring).
    A rerun reuses the copies, the features and matches; it maps again unless the model of an
    earlier run with the same photos and options is there.

    The Dask path (``uses_dask``) runs on ``cluster`` (None: a LocalCluster sized to the
    machine), which ``open_client(cluster)`` opens: a context manager giving a
    ``distributed.Client`` (or None: this process), normally
    ``pipeline.commands.sfm.open_sfm_client`` (``pipeline.runner.cluster``'s, which this package
    cannot import: the runner reads sfm workspaces). Without ``open_client`` the steps run
    locally; ValueError if ``options.parallel`` is dask."""
    from tqdm import tqdm

    photos = scan_photos(photo_dir)
    workspace = Path(workspace)
    if workspace.resolve() == Path(photo_dir).resolve():
        raise ValueError(f"WORKSPACE {workspace} is the photo folder; expected a folder of its own")
    workspace.mkdir(parents=True, exist_ok=True)
    warnings = photos.warnings()
    for line in warnings:
        log.warning("%s", line)
    previous = _previous(workspace, photos, options)
    if previous is not None:
        log.info("%s: the model of an earlier d2hc sfm with these photos and settings is there; "
                 "nothing to do", workspace)
        return previous
    _start_afresh_if_settings_changed(workspace, options)
    matcher = choose_matcher(photos, options)
    seconds: dict[str, float] = {}
    bar = tqdm(total=6, desc="sfm", unit="step", disable=not progress)
    if open_client is None and options.parallel == "dask":
        raise ValueError("sfm parallel dask: run_sfm needs open_client (e.g. "
                         "pipeline.commands.sfm.open_sfm_client)")
    with contextlib.ExitStack() as stack:
        if open_client is not None and uses_dask(options, cluster):
            steps = _dask_steps(stack, photos, workspace, matcher, options,
                                open_client(cluster or _default_cluster()), seconds)
        else:
            steps = [("copies", lambda: write_copies(photos, workspace / IMAGES_DIR,
                                                     options.max_size_px)),
                     ("features", lambda: extract_features(photos, workspace, options)),
                     ("matching", lambda: match(workspace, matcher, options))]
        for name, step in steps:
            log.info("sfm: %s (%d photos%s)", name, len(photos.photos),
                     f", {matcher}" if name == "matching" else "")
            started = time.perf_counter()
            step()
            seconds[name] = round(time.perf_counter() - started, 2)
            bar.update(2 if name == "copies+features" else 1)
    started = time.perf_counter()
    log.info("sfm: %s mapping", options.mapper)
    models = map_models(workspace, options)
    seconds["mapping"] = round(time.perf_counter() - started, 2)
    bar.update(1)
    if not models:
        bar.close()
        raise ValueError(f"{photo_dir}: SfM registered no photos ({len(photos.photos)} photos, "
                         f"{matcher} matching); expected overlapping photos of one scene")
    kept = max(models, key=lambda k: models[k].num_reg_images())
    rec, lens = models[kept], None
    if options.refine_camera_model is not None:
        started = time.perf_counter()
        log.info("sfm: lens refinement (%s%s)", options.refine_camera_model,
                 " and the principal point" if options.refine_principal_point else "")
        rec, refinement = refine_lens(rec, options.refine_camera_model,
                                      options.refine_principal_point, options.num_threads)
        lens = asdict(refinement)
        seconds["lens"] = round(time.perf_counter() - started, 2)
    bar.update(1)
    started = time.perf_counter()
    georef, more = georeference(rec, photos, options)
    seconds["georeference"] = round(time.perf_counter() - started, 3)
    bar.update(1)
    bar.close()
    for line in more:
        log.warning("%s", line)
    _write_model(rec, workspace / MODEL_DIR)
    left_out = _left_out(photos, models, kept)
    result = SfmResult(
        workspace=str(workspace), photos=len(photos.photos),
        registered=sorted(img.name for img in rec.images.values() if img.has_pose),
        left_out=left_out, skipped=dict(photos.skipped), cameras=_describe(rec),
        points=int(rec.num_points3D()),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
        mean_track_length=float(rec.compute_mean_track_length()), matcher=matcher,
        georeference=georef, lens_refinement=lens, seconds=seconds, warnings=warnings + more)
    summary = {**asdict(result), "options": asdict(options),
               "photo_names": [p.name for p in photos.photos]}
    write_text_atomic(workspace / SUMMARY_FILE, json.dumps(summary, indent=1))
    return result


_FEATURE_SETTINGS = ("max_size_px", "camera_model", "max_num_features")
_SETTINGS_FILE = ".d2hc_sfm_features.json"


def _start_afresh_if_settings_changed(workspace: Path, options: SfmOptions) -> None:
    """Copies, features and matches are reused only when made with the same copy size, lens
    model and feature count: otherwise they are removed before the steps run (the settings are
    recorded before the first step, so a run stopped half way is judged by them too)."""
    wanted = {k: getattr(options, k) for k in _FEATURE_SETTINGS}
    path = workspace / _SETTINGS_FILE
    try:
        recorded = json.loads(path.read_text())
    except (OSError, ValueError):
        recorded = None
    made = (workspace / IMAGES_DIR).exists() or (workspace / DATABASE_FILE).exists()
    if made and recorded != wanted:
        log.info("%s: copies and features were made with other settings (%s); made again",
                 workspace, recorded or "unknown")
        shutil.rmtree(workspace / IMAGES_DIR, ignore_errors=True)
        shutil.rmtree(workspace / BATCHES_DIR, ignore_errors=True)
        (workspace / DATABASE_FILE).unlink(missing_ok=True)
    write_text_atomic(path, json.dumps(wanted))


def _write_model(rec: "pycolmap.Reconstruction", folder: Path) -> None:
    """``rec`` as binary files in ``folder``, replacing what was there (``atomic_folder``)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    with atomic_folder(folder) as partial:
        rec.write_binary(str(partial))


_PLACEMENT_SETTINGS = ("parallel", "feature_batch_photos", "match_batch_pairs")
"""Options that say where the work runs, not what it makes: an earlier model stays valid."""


def _result_settings(options: dict) -> dict:
    return {k: v for k, v in options.items() if k not in _PLACEMENT_SETTINGS}


def _previous(workspace: Path, photos: PhotoFolder, options: SfmOptions) -> SfmResult | None:
    """The result of an earlier run in ``workspace`` with the same photos and options whose
    model is still there, else None."""
    path = workspace / SUMMARY_FILE
    if not path.is_file() or not (workspace / MODEL_DIR).is_dir():
        return None
    try:
        summary = json.loads(path.read_text())
    except ValueError:
        return None
    if _result_settings(summary.get("options") or {}) != _result_settings(asdict(options)) or \
            summary.get("photo_names") != [p.name for p in photos.photos]:
        return None
    fields = SfmResult.__dataclass_fields__
    return SfmResult(**{**{k: v for k, v in summary.items() if k in fields}, "reused": True})
