"""Copies, features and matching of ``d2hc sfm`` as Dask tasks (``SfmOptions.parallel``).

Plan, then execution (a ``distributed.Client``, or this process when the client is None):

- features: the photos of each camera group are cut into batches of
  ``SfmOptions.feature_batch_photos``; a task writes its batch's copies and extracts their SIFT
  features into a database of its own, ``WORKSPACE/.d2hc_sfm_batches/features-<key>.db``; the
  driver merges the batch databases into ``WORKSPACE/database.db`` as the local path makes it:
  one camera (and rig) per camera group, every image under its own name with its keypoints,
  descriptors and GPS prior.
- matching: the driver lists the pairs the chosen matcher would match (pycolmap's own pair
  generators, run on the merged database) and cuts them into batches of
  ``SfmOptions.match_batch_pairs``; a task copies the images of its pairs (same ids) into a
  database of its own and matches and verifies them there (``pycolmap.match_image_pairs``); the
  driver writes the matches and two-view geometries into ``database.db``.

Resume: a batch database appears under its final name only once its task finished
(``atomic_path``), so a rerun keeps those and redoes the others; a killed task leaves a hidden
temporary, which the rerun removes. A batch's key is a digest of what it holds (photo names and
feature settings; image pairs), so a file is never taken for another batch. Writing the matches
skips pairs already in ``database.db``, so a merge stopped half way is finished by a rerun. The
batch folder is removed once ``database.db`` holds everything.

Not safe: two ``d2hc sfm`` runs on one workspace at the same time.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.io.atomic import atomic_path, temporary_name
from pipeline.pycolmap_import import pycolmap
from pipeline.sfm.photos import Photo, PhotoFolder, camera_groups
from pipeline.sfm.steps import (extract_group, matching_options, names_with_keypoints,
                                pairing_options, verification_options, write_copy)
from pipeline.sfm.workspace import DATABASE_FILE, IMAGES_DIR

log = logging.getLogger("d2hc.sfm")

BATCHES_DIR = ".d2hc_sfm_batches"
"""Folder of the batch databases, inside the workspace (removed when done)."""


class BatchesFailed(RuntimeError):
    """Some batches raised; the finished ones are kept for the rerun."""

    exit_status = 3
    """``d2hc sfm`` stops with this status (incomplete, as ``d2hc run``): a rerun continues."""


@dataclass(frozen=True)
class FeatureBatch:
    """Photos of one camera group whose features one task extracts."""

    group: int
    """Index of the camera group (``camera_groups`` order)."""
    photos: tuple[Photo, ...]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.photos]


@dataclass(frozen=True)
class MatchBatch:
    """Image pairs (database image ids) that one task matches and verifies."""

    pairs: tuple[tuple[int, int], ...]


def _digest(payload) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def feature_batch_path(workspace: Path, batch: FeatureBatch, options) -> Path:
    """Where the database of ``batch`` goes; its name changes with the photos and with the
    settings the features depend on."""
    settings = {k: getattr(options, k) for k in ("max_size_px", "camera_model",
                                                 "max_num_features")}
    return workspace / BATCHES_DIR / f"features-{_digest([batch.names, settings])}.db"


def match_batch_path(workspace: Path, batch: MatchBatch) -> Path:
    """Where the database of ``batch`` goes."""
    return workspace / BATCHES_DIR / f"matches-{_digest(batch.pairs)}.db"


# --- plan -----------------------------------------------------------------------------------------
def plan_feature_batches(photos: PhotoFolder, per_batch: int) -> list[FeatureBatch]:
    """The photos of each camera group in runs of ``per_batch`` (in name order)."""
    batches = []
    for group, members in enumerate(camera_groups(photos.photos).values()):
        for start in range(0, len(members), per_batch):
            batches.append(FeatureBatch(group, tuple(members[start:start + per_batch])))
    return batches


def plan_match_batches(database: Path, matcher: str, options) -> list[MatchBatch]:
    """The pairs ``matcher`` matches in ``database`` (pycolmap's pair generator of the local
    path), in runs of ``options.match_batch_pairs``."""
    generators = {"exhaustive": pycolmap.ExhaustivePairGenerator,
                  "spatial": pycolmap.SpatialPairGenerator,
                  "sequential": pycolmap.SequentialPairGenerator}
    db = pycolmap.Database.open(str(database))
    try:
        pairs = generators[matcher](pairing_options(matcher, options), db).all_pairs()
    finally:
        db.close()
    pairs = [(int(a), int(b)) for a, b in pairs]
    step = options.match_batch_pairs
    return [MatchBatch(tuple(pairs[k:k + step])) for k in range(0, len(pairs), step)]


# --- tasks (run on a worker) ----------------------------------------------------------------------
def task_threads(num_threads: int) -> int:
    """COLMAP threads of one task: ``num_threads`` when set (> 0); else, on a Dask worker, the
    task's share of its host's CPUs, which the cluster's worker setup
    (``pipeline.runner.cluster.WorkerSetup``) gives torch as its thread count; else all CPUs
    (-1, this process)."""
    if num_threads > 0:
        return num_threads
    try:
        from distributed import get_worker

        get_worker()
    except ValueError:                   # not on a worker: the batches run in this process
        return -1
    import torch

    return max(1, torch.get_num_threads())


def feature_task(batch: FeatureBatch, workspace: str, options) -> str:
    """Write the copies of ``batch`` and extract their features into the batch's database;
    its path. ValueError naming the photos COLMAP did not read."""
    workspace = Path(workspace)
    images = workspace / IMAGES_DIR
    images.mkdir(parents=True, exist_ok=True)
    for photo in batch.photos:
        write_copy(photo, images, options.max_size_px)
    target = feature_batch_path(workspace, batch, options)
    threads = task_threads(options.num_threads)
    with atomic_path(target, side_files=True) as tmp:
        extract_group(tmp, images, batch.names, options, threads)
        missing = sorted(set(batch.names) - names_with_keypoints(tmp))
        if missing:
            raise ValueError(f"{images}: COLMAP extracted no features from {', '.join(missing)}; "
                             "expected readable JPEG/PNG/TIFF copies")
    return str(target)


def match_task(batch: MatchBatch, workspace: str, options) -> str:
    """Match and verify the pairs of ``batch`` in a database of their images only; its path."""
    workspace = Path(workspace)
    target = match_batch_path(workspace, batch)
    threads = task_threads(options.num_threads)
    with atomic_path(target, side_files=True) as tmp:
        names = copy_images(workspace / DATABASE_FILE, tmp, batch.pairs)
        pairs_file = temporary_name(target.with_suffix(".txt"))
        try:
            pairs_file.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in batch.pairs))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = pairs_file
            pycolmap.match_image_pairs(tmp, matching_options=matching_options(threads),
                                       pairing_options=pairing,
                                       verification_options=verification_options(options),
                                       device=pycolmap.Device.cpu)
        finally:
            pairs_file.unlink(missing_ok=True)
        db = pycolmap.Database.open(str(tmp))
        try:
            undone = [p for p in batch.pairs if not db.exists_matches(*p)]
        finally:
            db.close()
        if undone:
            raise ValueError(f"{target.name}: COLMAP matched {len(batch.pairs) - len(undone)} of "
                             f"its {len(batch.pairs)} pairs (e.g. not {undone[0]})")
    return str(target)


# --- databases ------------------------------------------------------------------------------------
def open_shared_database(path: Path, attempts: int = 12):
    """``pycolmap.Database.open(path)`` for a database that other tasks open at the same time:
    COLMAP opens a database for writing (it creates missing tables), so two processes opening
    it at once can meet SQLite's lock ("database is locked"); each such attempt is retried after
    a growing pause (0.05 s doubling, up to 1 s), ``attempts`` times in all."""
    pause = 0.05
    for attempt in range(attempts):
        try:
            return pycolmap.Database.open(str(path))
        except RuntimeError:
            if attempt == attempts - 1:
                raise
            time.sleep(pause)
            pause = min(2 * pause, 1.0)


def copy_images(source: Path, target: Path, pairs) -> dict[int, str]:
    """The images of ``pairs`` with their cameras, rigs, frames, keypoints and descriptors, from
    the database ``source`` into the new database ``target``, under the same ids; id -> name."""
    ids = sorted({i for pair in pairs for i in pair})
    src = open_shared_database(source)
    dst = pycolmap.Database.open(str(target))
    try:
        for camera in src.read_all_cameras():
            dst.write_camera(camera, use_camera_id=True)
        for rig in src.read_all_rigs():
            dst.write_rig(rig, use_rig_id=True)
        names = {}
        for image_id in ids:
            image = src.read_image(image_id)
            names[image_id] = image.name
            dst.write_frame(src.read_frame(image.frame_id), use_frame_id=True)
            dst.write_image(image, use_image_id=True)     # after its frame, which it names
            dst.write_keypoints(image_id, src.read_keypoints(image_id))
            dst.write_descriptors(image_id, src.read_descriptors(image_id))
        return names
    finally:
        dst.close()
        src.close()


def merge_feature_batches(batches: list[FeatureBatch], paths: list[Path], target: Path) -> None:
    """Write ``target`` (atomically) from the batch databases: per camera group one camera (the
    one its first batch made) and one rig; per photo its image, frame, GPS prior, keypoints and
    descriptors, in group then batch order."""
    with atomic_path(target, side_files=True) as tmp:
        out = pycolmap.Database.open(str(tmp))
        try:
            cameras: dict[int, int] = {}
            for batch, path in zip(batches, paths):
                src = pycolmap.Database.open(str(path))
                try:
                    if batch.group not in cameras:
                        cameras[batch.group] = _write_camera_and_rig(out, src)
                    _copy_batch_images(src, out, cameras[batch.group], batch.names)
                finally:
                    src.close()
        finally:
            out.close()


def _write_camera_and_rig(out, src) -> int:
    """The one camera of the batch database ``src`` into ``out``, with a rig of its own; its
    id in ``out``."""
    (camera,) = src.read_all_cameras()
    camera_id = out.write_camera(camera)
    rig = pycolmap.Rig()
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id))
    out.write_rig(rig)
    return camera_id


def _copy_batch_images(src, out, camera_id: int, names: list[str]) -> None:
    """Images ``names`` of ``src`` into ``out`` under ``camera_id``: image, frame, GPS prior,
    keypoints, descriptors."""
    priors = {p.corr_data_id.id: p for p in src.read_all_pose_priors()}
    (rig,) = [r for r in out.read_all_rigs()
              if r.ref_sensor_id == pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id)]
    for name in names:
        image = src.read_image_with_name(name)
        new = pycolmap.Image(name=name, camera_id=camera_id)
        image_id = out.write_image(new)
        data_id = pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id),
                                  image_id)
        frame = pycolmap.Frame()
        frame.rig_id = rig.rig_id
        frame.add_data_id(data_id)
        out.write_frame(frame)
        prior = priors.get(image.image_id)
        if prior is not None:
            prior.corr_data_id = data_id
            out.write_pose_prior(prior)
        out.write_keypoints(image_id, src.read_keypoints(image.image_id))
        out.write_descriptors(image_id, src.read_descriptors(image.image_id))


def write_matches(database: Path, batches: list[MatchBatch], paths: list[Path]) -> int:
    """Matches and two-view geometries of every pair of ``batches`` from their databases into
    ``database`` (also the empty ones of pairs without matches, as the local path writes them),
    skipping pairs it holds already; the pairs written."""
    db = pycolmap.Database.open(str(database))
    written = 0
    try:
        for batch, path in zip(batches, paths):
            src = pycolmap.Database.open(str(path))
            try:
                for a, b in batch.pairs:
                    if not db.exists_matches(a, b):
                        db.write_matches(a, b, src.read_matches(a, b))
                        written += 1
                    if not db.exists_two_view_geometry(a, b) \
                            and src.exists_two_view_geometry(a, b):
                        db.write_two_view_geometry(a, b, src.read_two_view_geometry(a, b))
            finally:
                src.close()
    finally:
        db.close()
    return written


# --- execution ------------------------------------------------------------------------------------
def run_batches(client, task, batches: list, workspace: Path, options) -> list[Path]:
    """``task(batch, workspace, options)`` for every batch, on the client's workers (in this
    process when ``client`` is None); the batch databases' paths, in batch order. BatchesFailed
    after all ran when some raised."""
    if client is None:
        results, errors = [], {}
        for k, batch in enumerate(batches):
            try:
                results.append(task(batch, str(workspace), options))
            except Exception as exc:     # noqa: BLE001 (reported below, with the others)
                errors[k] = exc
    else:
        futures = client.map(task, batches, workspace=str(workspace), options=options,
                             pure=False)
        results = client.gather(futures, errors="skip")
        errors = {k: f.exception() for k, f in enumerate(futures) if f.status == "error"}
    if errors:
        k, first = next(iter(errors.items()))
        raise BatchesFailed(f"{workspace}: {len(errors)} of {len(batches)} sfm batches failed "
                            f"(batch {k}: {type(first).__name__}: {first}); the others are kept: "
                            "run d2hc sfm again to redo only these")
    return [Path(p) for p in results]


def features_on_cluster(client, photos: PhotoFolder, workspace: Path, options) -> None:
    """Copies and features of every photo as batch tasks, merged into ``database.db``; nothing
    to do when it holds every photo's keypoints already."""
    database = workspace / DATABASE_FILE
    names = {p.name for p in photos.photos}
    if names <= names_with_keypoints(database):
        return
    folder = workspace / BATCHES_DIR
    folder.mkdir(parents=True, exist_ok=True)
    _remove_temporaries(folder)
    batches = plan_feature_batches(photos, options.feature_batch_photos)
    todo = [b for b in batches
            if set(b.names) != _finished_names(feature_batch_path(workspace, b, options))]
    log.info("sfm: features in %d batches (%d reused)", len(batches), len(batches) - len(todo))
    run_batches(client, feature_task, todo, workspace, options)
    paths = [feature_batch_path(workspace, b, options) for b in batches]
    merge_feature_batches(batches, paths, database)
    for path in paths:
        path.unlink(missing_ok=True)


def match_on_cluster(client, workspace: Path, matcher: str, options) -> None:
    """Match and verify the pairs ``matcher`` picks as batch tasks, written into
    ``database.db``; batches whose pairs it holds are skipped, finished batch databases
    reused."""
    database = workspace / DATABASE_FILE
    folder = workspace / BATCHES_DIR
    folder.mkdir(parents=True, exist_ok=True)
    _remove_temporaries(folder)
    batches = plan_match_batches(database, matcher, options)
    db = pycolmap.Database.open(str(database))
    try:
        open_batches = [b for b in batches
                        if not all(db.exists_two_view_geometry(*pair) for pair in b.pairs)]
    finally:
        db.close()
    todo = [b for b in open_batches if not match_batch_path(workspace, b).is_file()]
    log.info("sfm: %d pairs in %d batches (%d matched, %d reused)",
             sum(len(b.pairs) for b in batches), len(batches), len(batches) - len(open_batches),
             len(open_batches) - len(todo))
    run_batches(client, match_task, todo, workspace, options)
    write_matches(database, open_batches, [match_batch_path(workspace, b) for b in open_batches])
    shutil.rmtree(folder, ignore_errors=True)


def _finished_names(path: Path) -> set[str]:
    """The photos a batch database holds features of (none when it is unreadable: redone)."""
    try:
        return names_with_keypoints(path)
    except Exception as exc:             # noqa: BLE001 (pycolmap raises its own types)
        log.warning("%s: unreadable (%s); its batch is redone", path, exc)
        return set()


def _remove_temporaries(folder: Path) -> None:
    """Hidden temporaries that killed tasks left in ``folder`` (only while no task runs)."""
    for stale in folder.glob(".*"):
        if stale.is_file():
            stale.unlink(missing_ok=True)


