"""``d2hc sfm`` with copies, features and matching as Dask batch tasks, on a real LocalCluster of
2 worker processes: the database it merges holds what the local path's holds (images by name,
one camera per camera group, keypoint counts), mapping registers the same photos, a failed batch
is redone on the rerun while finished ones are reused, and contradictory settings are refused.

The photos: the 12 caliterra test photos at 320x240, every other one relabelled as a second
camera model, so that each camera group is split over two feature batches."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.config import ClusterSection
from pipeline.pycolmap_import import pycolmap
from pipeline.commands.sfm import open_sfm_client
from pipeline.sfm import SfmOptions, run_sfm
from pipeline.sfm.parallel import BATCHES_DIR, BatchesFailed, match_on_cluster
from pipeline.sfm.photos import camera_groups, scan_photos
from pipeline.sfm.reconstruct import _start_afresh_if_settings_changed, uses_dask

PHOTOS = Path(__file__).resolve().parents[1] / "data" / "caliterra" / "photos"
# one COLMAP thread everywhere: seeded, both paths are then deterministic (with the local path
# on all cores COLMAP's threads order its sums differently run to run, and before the seed one
# such run registered 3 of the 12 photos)
OPTIONS = SfmOptions(max_size_px=320, feature_batch_photos=4, match_batch_pairs=20,
                     num_threads=1)
BROKEN = "IMG_9386.jpg"


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    """12 photos at 320x240 with their EXIF; the odd ones from a camera model "... B"."""
    folder = tmp_path_factory.mktemp("two_cameras")
    for k, path in enumerate(sorted(PHOTOS.glob("*.jpg"))):
        with Image.open(path) as image:
            exif = image.getexif()
            for ifd in (0x8825, 0x8769):
                exif.get_ifd(ifd)
            if k % 2:
                exif[0x0110] = f"{exif.get(0x0110, '')} B"
            image.resize((320, 240), Image.Resampling.LANCZOS).save(
                folder / path.name, quality=95, exif=exif.tobytes())
    assert len(camera_groups(scan_photos(folder).photos)) == 2
    return folder


@pytest.fixture(scope="module")
def scheduler():
    """The address of a LocalCluster of 2 worker processes of 1 thread."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        yield cluster.scheduler_address


class Lines(logging.Handler):
    """The messages ``d2hc.sfm`` logs (INFO and up) within ``with Lines() as lines:``."""

    def __init__(self):
        super().__init__()
        self.lines: list[str] = []
        self.logger = logging.getLogger("d2hc.sfm")

    def emit(self, record):
        self.lines.append(record.getMessage())

    def __enter__(self):
        self.level = self.logger.level
        self.logger.setLevel(logging.INFO)
        self.logger.addHandler(self)
        return self.lines

    def __exit__(self, *exc):
        self.logger.removeHandler(self)
        self.logger.setLevel(self.level)


@pytest.fixture(scope="module")
def local_run(photos, tmp_path_factory):
    """(workspace, SfmResult) of the local path."""
    workspace = tmp_path_factory.mktemp("local") / "ws"
    return workspace, run_sfm(photos, workspace, SfmOptions(**{**vars(OPTIONS),
                                                               "parallel": "local"}))


@pytest.fixture(scope="module")
def resumed_run(photos, scheduler, tmp_path_factory):
    """The Dask path (auto, with a scheduler given) run twice: first with one photo's copy
    unreadable, so that its batch fails; then, the copy removed and a killed task's temporary
    left in the batch folder, again. (workspace, the first run's error, batch files after it,
    the rerun's SfmResult, its log lines)."""
    workspace = tmp_path_factory.mktemp("dask") / "ws"
    workspace.mkdir()
    _start_afresh_if_settings_changed(workspace, OPTIONS)   # or the broken copy is wiped
    (workspace / "images").mkdir()
    (workspace / "images" / BROKEN).write_bytes(b"not a jpeg")
    cluster = ClusterSection(scheduler_address=scheduler)
    with pytest.raises(BatchesFailed) as failed:
        run_sfm(photos, workspace, OPTIONS, cluster=cluster, open_client=open_sfm_client)
    batches = workspace / BATCHES_DIR
    after_failure = sorted(p.name for p in batches.iterdir())
    (workspace / "images" / BROKEN).unlink()
    stale = batches / ".features-0123.tmp-dead.db"
    stale.write_bytes(b"half a database")
    with Lines() as lines:
        result = run_sfm(photos, workspace, OPTIONS, cluster=cluster, open_client=open_sfm_client)
    return workspace, str(failed.value), after_failure, result, lines


def _contents(workspace: Path) -> dict:
    """name -> (camera model, size, params, keypoints, has GPS prior); and the photos' split
    into cameras (sets of names sharing one camera)."""
    db = pycolmap.Database.open(str(workspace / "database.db"))
    try:
        priors = {p.corr_data_id.id for p in db.read_all_pose_priors()}
        images, by_camera = {}, {}
        for img in db.read_all_images():
            cam = db.read_camera(img.camera_id)
            images[img.name] = (cam.model.name, cam.width, cam.height, list(cam.params),
                                db.num_keypoints_for_image(img.image_id), img.image_id in priors)
            by_camera.setdefault(img.camera_id, set()).add(img.name)
        return {"images": images, "cameras": sorted(sorted(v) for v in by_camera.values()),
                "num_cameras": db.num_cameras(), "num_rigs": db.num_rigs()}
    finally:
        db.close()


def test_the_dask_database_holds_the_local_images_cameras_and_keypoints(local_run, resumed_run,
                                                                        photos):
    local, dask = _contents(local_run[0]), _contents(resumed_run[0])
    assert dask == local
    groups = camera_groups(scan_photos(photos).photos).values()
    assert local["cameras"] == sorted(sorted(p.name for p in g) for g in groups)
    assert local["num_cameras"] == local["num_rigs"] == 2 and len(local["images"]) == 12
    assert all(keypoints > 100 and gps for *_, keypoints, gps in dask["images"].values())


def test_mapping_registers_the_same_photos_on_either_path(local_run, resumed_run):
    _, local = local_run
    *_, dask, _ = resumed_run
    assert "copies+features" in dask.seconds and "copies" in local.seconds   # the paths ran
    assert dask.registered == local.registered and len(local.registered) == 12
    assert dask.georeference["crs"] == local.georeference["crs"] == "EPSG:32614"


def test_a_failed_batch_is_redone_and_the_finished_ones_are_reused(resumed_run):
    workspace, error, after_failure, result, lines = resumed_run
    assert BROKEN in error and "1 of 4 sfm batches failed" in error and "again" in error
    assert len([n for n in after_failure if n.startswith("features-")]) == 3
    assert "sfm: features in 4 batches (3 reused)" in lines
    assert BROKEN in result.registered
    assert not (workspace / BATCHES_DIR).exists()      # the stale temporary too, once merged


def test_matching_redoes_only_the_batches_with_missing_pairs(resumed_run, scheduler, tmp_path):
    from distributed import Client

    workspace = tmp_path / "ws"
    shutil.copytree(resumed_run[0] / "images", workspace / "images")
    shutil.copy(resumed_run[0] / "database.db", workspace / "database.db")
    db = pycolmap.Database.open(str(workspace / "database.db"))
    pair = pycolmap.pair_id_to_image_pair(db.read_two_view_geometries()[0][5])
    inliers = len(db.read_two_view_geometry(*pair).inlier_matches)
    db.delete_matches(*pair)
    db.delete_two_view_geometry(*pair)
    db.close()
    with Lines() as lines, Client(scheduler) as client:
        match_on_cluster(client, workspace, "exhaustive", OPTIONS)
    assert "sfm: 66 pairs in 4 batches (3 matched, 0 reused)" in lines
    db = pycolmap.Database.open(str(workspace / "database.db"))
    try:
        assert db.num_matched_image_pairs() == 66
        assert abs(len(db.read_two_view_geometry(*pair).inlier_matches) - inliers) <= 3
    finally:
        db.close()


@pytest.mark.parametrize("field, value, message", [
    ("parallel", "gpu", "sfm parallel must be auto, local or dask, got 'gpu'"),
    ("feature_batch_photos", 0, "sfm feature_batch_photos must be >= 1, got 0"),
    ("match_batch_pairs", -2, "sfm match_batch_pairs must be >= 1, got -2")])
def test_bad_settings_are_refused_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        SfmOptions(**{field: value})


@pytest.mark.parametrize("flags, message", [
    (["--parallel", "local", "--workers", "2"], "--workers place Dask tasks; --parallel local"),
    (["--workers", "2", "--scheduler", "tcp://10.0.0.1:8786"],
     "--workers size the LocalCluster that d2hc starts; with --scheduler tcp://10.0.0.1:8786")])
def test_contradictory_cluster_flags_are_a_usage_error(flags, message, tmp_path, capsys):
    assert main(["sfm", str(PHOTOS), str(tmp_path / "ws"), "--no-progress", *flags]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "ws").exists()


@pytest.mark.parametrize("parallel, cluster, expected", [
    ("auto", None, False),                                     # one machine: COLMAP's threads
    ("auto", ClusterSection(n_workers=2), False),
    ("auto", ClusterSection(scheduler_address="tcp://head:8786"), True),
    ("auto", ClusterSection(scheduler_address="synchronous"), False),
    ("local", ClusterSection(scheduler_address="tcp://head:8786"), False),
    ("dask", None, True)])
def test_auto_runs_on_dask_only_on_a_cluster(parallel, cluster, expected):
    assert uses_dask(SfmOptions(parallel=parallel), cluster) is expected


def test_sizing_a_local_cluster_on_the_command_line_asks_for_dask():
    from argparse import Namespace

    from pipeline.commands.sfm import cluster_from_args

    args = Namespace(parallel="auto", workers=2, threads_per_worker=None, scheduler=None)
    parallel, cluster = cluster_from_args(args)
    assert parallel == "dask" and (cluster.n_workers, cluster.threads_per_worker) == (2, 1)
    assert cluster_from_args(Namespace(parallel="auto", workers=None, threads_per_worker=None,
                                       scheduler=None)) == ("auto", None)
