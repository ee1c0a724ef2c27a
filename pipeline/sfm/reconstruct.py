"""``d2hc sfm``: photos to a georeferenced COLMAP workspace with pycolmap.

Steps, each skipped on a rerun when its output is complete (``workspace`` names the files):

1. copies: each usable photo upright (EXIF orientation applied) at ``max_size_px``, EXIF kept;
2. features: SIFT per camera group (one camera per make + model + size + focal);
3. matching: exhaustive up to ``exhaustive_max_photos``, else spatial by GPS (sequential
   without GPS);
4. mapping: incremental (or global) mapping; the largest model is kept and every photo left out
   is named with the reason;
5. georeference: from the photos' GPS in their UTM zone, less a whole-kilometre offset: the
   model's up (minus the mean viewing direction) turned to +Z, then scale, heading and shift
   fitted robustly to the horizontal GPS positions and the height shift to their altitudes
   (``pipeline.georef.fit_ground_similarity``: a 3D fit to consumer-GPS altitudes tilts small
   blocks); the residuals are reported (RMS, CE90, LE90). Without GPS the model stays in its
   own frame.

Convention: see ``pipeline.sfm.workspace`` (model + offset = CRS coordinates).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image, ImageOps

from pipeline.georef import (fit_ground_similarity, kilometre_offset, lonlat_to_crs,
                             position_residuals, utm_crs)
from pipeline.io.atomic import atomic_folder, atomic_path, write_text_atomic
from pipeline.pycolmap_import import pycolmap
from pipeline.sfm.photos import PhotoFolder, camera_groups, scan_photos
from pipeline.sfm.workspace import (DATABASE_FILE, IMAGES_DIR, MAPPING_DIR, MODEL_DIR,
                                    SUMMARY_FILE)
from tiling.ground import estimate_up

log = logging.getLogger("d2hc.sfm")


@dataclass(frozen=True)
class SfmOptions:
    """Settings of ``d2hc sfm``."""

    max_size_px: int = 1600
    """Longest side of the copies that features are found on and that MVS reads."""
    matcher: Literal["auto", "exhaustive", "spatial", "sequential"] = "auto"
    """auto: exhaustive up to exhaustive_max_photos, else spatial (GPS) or sequential."""
    exhaustive_max_photos: int = 60
    """Largest set matched exhaustively under matcher=auto."""
    spatial_neighbors: int = 30
    """Spatial matching: each photo is matched with this many nearest photos by GPS."""
    mapper: Literal["incremental", "global"] = "incremental"
    """COLMAP's incremental mapper, or GLOMAP's global one."""
    camera_model: str = "SIMPLE_RADIAL"
    """The lens model of every camera (undistorted by ``d2hc run``)."""
    max_num_features: int = 8192
    """SIFT features per photo at most."""
    gps_accuracy_m: float = 10.0
    """RANSAC threshold of the GPS alignment: consumer GPS in photos' EXIF is off by metres
    (caliterra's compact camera: ~10 m between consecutive photos)."""
    num_threads: int = -1
    """Threads of every COLMAP step (-1: all cores)."""

    def __post_init__(self) -> None:
        if self.max_size_px < 64:
            raise ValueError(f"sfm max_size_px must be >= 64, got {self.max_size_px}")
        if self.matcher not in ("auto", "exhaustive", "spatial", "sequential"):
            raise ValueError(f"sfm matcher must be auto, exhaustive, spatial or sequential, got "
                             f"{self.matcher!r}")
        if self.mapper not in ("incremental", "global"):
            raise ValueError(f"sfm mapper must be incremental or global, got {self.mapper!r}")
        if not self.gps_accuracy_m > 0:
            raise ValueError(f"sfm gps_accuracy_m must be > 0, got {self.gps_accuracy_m}")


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
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    reused: bool = False
    """True when an earlier run's model was kept (same photos and options): nothing redone."""


# --- steps ----------------------------------------------------------------------------------------
def write_copies(photos: PhotoFolder, images_dir: Path, max_size_px: int) -> None:
    """Upright copies at ``max_size_px`` (never upscaled), EXIF kept with orientation 1; a copy
    already there is kept (each written atomically)."""
    images_dir.mkdir(parents=True, exist_ok=True)
    for photo in photos.photos:
        target = images_dir / photo.name
        if target.is_file():
            continue
        with Image.open(photo.path) as image:
            exif = image.getexif()
            for ifd in (0x8825, 0x8769):
                exif.get_ifd(ifd)                  # loaded, so that tobytes writes them back
            upright = ImageOps.exif_transpose(image).convert("RGB")
        exif[0x0112] = 1
        scale = max_size_px / max(upright.size)
        if scale < 1:
            size = (max(1, round(upright.width * scale)), max(1, round(upright.height * scale)))
            upright = upright.resize(size, Image.Resampling.LANCZOS)
        fmt = "JPEG" if target.suffix.lower() in (".jpg", ".jpeg") else None
        with atomic_path(target) as tmp:   # keeps the suffix, from which PIL picks other formats
            upright.save(tmp, format=fmt, quality=95, exif=exif.tobytes())


def extract_features(photos: PhotoFolder, workspace: Path, options: SfmOptions) -> None:
    """SIFT features of every copy into the database; one camera per camera group."""
    database = workspace / DATABASE_FILE
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_size_px
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    done = _names_in_database(database)
    for group in camera_groups(photos.photos).values():
        names = [p.name for p in group if p.name not in done]
        if not names:
            continue
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = options.camera_model
        pycolmap.extract_features(database, workspace / IMAGES_DIR, image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)


def _names_in_database(database: Path) -> set[str]:
    """Names of the images whose keypoints the database holds."""
    if not database.is_file():
        return set()
    db = pycolmap.Database.open(str(database))
    try:
        return {img.name for img in db.read_all_images() if db.exists_keypoints(img.image_id)}
    finally:
        db.close()


def choose_matcher(photos: PhotoFolder, options: SfmOptions) -> str:
    """The matcher ``options.matcher`` means for these photos."""
    if options.matcher != "auto":
        if options.matcher == "spatial" and not any(p.has_gps for p in photos.photos):
            raise ValueError(f"{photos.root}: sfm matcher spatial needs GPS in the photos' EXIF; "
                             "none has it (use exhaustive or sequential)")
        return options.matcher
    if len(photos.photos) <= options.exhaustive_max_photos:
        return "exhaustive"
    return "spatial" if sum(p.has_gps for p in photos.photos) >= 3 else "sequential"


def match(workspace: Path, matcher: str, options: SfmOptions) -> None:
    """Match and verify image pairs (COLMAP skips the pairs it has already matched)."""
    database = workspace / DATABASE_FILE
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    common = dict(matching_options=matching, device=pycolmap.Device.cpu)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, **common)
    elif matcher == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.max_num_neighbors = options.spatial_neighbors
        pycolmap.match_spatial(database, pairing_options=pairing, **common)
    else:
        pycolmap.match_sequential(database, **common)


def map_models(workspace: Path, options: SfmOptions) -> dict[int, "pycolmap.Reconstruction"]:
    """Every model the mapper makes, also written to ``WORKSPACE/mapping/<k>/``."""
    out = workspace / MAPPING_DIR
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if options.mapper == "global":
        glob = pycolmap.GlobalPipelineOptions()
        return pycolmap.global_mapping(workspace / DATABASE_FILE, workspace / IMAGES_DIR, out,
                                       options=glob)
    incremental = pycolmap.IncrementalPipelineOptions()
    incremental.num_threads = options.num_threads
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
    scale, R, t, inliers = fit_ground_similarity(centres, up, gps - offset,
                                                 options.gps_accuracy_m)
    if inliers.sum() < 3:
        return None, [f"{photos.root}: fewer than 3 camera centres fit the GPS positions within "
                      f"{options.gps_accuracy_m:g} m (sfm gps_accuracy_m); the model stays in its "
                      "own frame"]
    rec.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(R), t))
    centres = np.array([rec.images[img.image_id].projection_center() for img, _ in located])
    residuals = position_residuals(centres, gps - offset)
    residuals["inliers"] = int(inliers.sum())
    record = {"crs": crs, "offset_m": offset.tolist(), "scale": float(scale),
              "gps_residuals": residuals,
              "positions_m": {img.name: {"camera": c.tolist(), "gps": g.tolist()}
                              for (img, _), c, g in zip(located, centres, gps - offset)},
              "per_photo_m": {img.name: float(np.hypot(*(c - g)[:2]))
                              for (img, _), c, g in zip(located, centres, gps - offset)}}
    warnings = []
    if residuals["rms_horizontal_m"] > 2 * options.gps_accuracy_m:
        warnings.append(f"camera centres are {residuals['rms_horizontal_m']:.1f} m RMS from the "
                        "GPS positions (horizontal): check the GPS or the model")
    return record, warnings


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
def run_sfm(photo_dir: str | os.PathLike, workspace: str | os.PathLike,
            options: SfmOptions = SfmOptions(), progress: bool = False) -> SfmResult:
    """Photos in ``photo_dir`` -> a COLMAP workspace in ``workspace`` (see the module docstring).
    A rerun reuses the copies, the features and matches; it maps again unless the model of an
    earlier run with the same photos and options is there."""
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
    steps = [("copies", lambda: write_copies(photos, workspace / IMAGES_DIR, options.max_size_px)),
             ("features", lambda: extract_features(photos, workspace, options)),
             ("matching", lambda: match(workspace, matcher, options))]
    bar = tqdm(total=5, desc="sfm", unit="step", disable=not progress)
    for name, step in steps:
        log.info("sfm: %s (%d photos%s)", name, len(photos.photos),
                 f", {matcher}" if name == "matching" else "")
        started = time.perf_counter()
        step()
        seconds[name] = round(time.perf_counter() - started, 2)
        bar.update(1)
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
    rec = models[kept]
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
        georeference=georef, seconds=seconds, warnings=warnings + more)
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
        (workspace / DATABASE_FILE).unlink(missing_ok=True)
    write_text_atomic(path, json.dumps(wanted))


def _write_model(rec: "pycolmap.Reconstruction", folder: Path) -> None:
    """``rec`` as binary files in ``folder``, replacing what was there (``atomic_folder``)."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    with atomic_folder(folder) as partial:
        rec.write_binary(str(partial))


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
    if summary.get("options") != asdict(options) or \
            summary.get("photo_names") != [p.name for p in photos.photos]:
        return None
    fields = SfmResult.__dataclass_fields__
    return SfmResult(**{**{k: v for k, v in summary.items() if k in fields}, "reused": True})
