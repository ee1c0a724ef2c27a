"""Atomic writers (``pipeline.io.atomic``) and the call sites that use them: a failed or
interrupted write leaves the old file or folder as it was and no temporary behind."""

import errno

import cv2
import numpy as np
import pytest

import pipeline.image_io
from pipeline.io import atomic
from pipeline.io.atomic import (atomic_folder, atomic_path, atomic_write, remove_folder,
                                remove_leftovers, write_text_atomic)
from pipeline.io.mvsnet_cam import read_cam_file, write_cam_file


class Boom(RuntimeError):
    pass


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture
def full_disk(monkeypatch):
    """The disk fills up once the data is written, before it is renamed into place."""
    def fsync(path):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(atomic, "_fsync", fsync)


# --- files ----------------------------------------------------------------------------------
def test_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    write_text_atomic(path, "old")
    write_text_atomic(path, "new")
    assert path.read_text() == "new"
    assert _names(tmp_path) == ["a.json"]


def test_an_error_mid_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"old contents")
    with pytest.raises(Boom), atomic_write(path) as f:
        f.write(b"half of the new")
        raise Boom
    assert path.read_bytes() == b"old contents"
    assert _names(tmp_path) == ["a.bin"]


def test_a_full_disk_keeps_the_old_file(tmp_path, full_disk):
    path = tmp_path / "a.txt"
    path.write_text("old")
    with pytest.raises(OSError, match="No space"):
        write_text_atomic(path, "new")
    assert path.read_text() == "old"
    assert _names(tmp_path) == ["a.txt"]


def test_atomic_path_is_a_hidden_sibling_with_the_suffix(tmp_path):
    path = tmp_path / "dsm.tif"
    with atomic_path(path) as first:            # two attempts at once never share a temporary
        with atomic_path(path) as second:
            assert first.parent == tmp_path and first.name.startswith(".dsm.")
            assert first.suffix == ".tif" and first != second
            first.write_bytes(b"first")
            second.write_bytes(b"second")
        assert path.read_bytes() == b"second"
    assert path.read_bytes() == b"first"        # the last one to finish wins, whole
    assert _names(tmp_path) == ["dsm.tif"]


def test_atomic_path_removes_side_files_on_error(tmp_path):
    path = tmp_path / "dsm.tif"
    path.write_bytes(b"old")
    with pytest.raises(Boom), atomic_path(path, side_files=True) as tmp:
        tmp.write_bytes(b"partial raster")
        tmp.with_name(tmp.name + ".aux.xml").write_text("<PAMDataset/>")
        raise Boom
    assert path.read_bytes() == b"old"
    assert _names(tmp_path) == ["dsm.tif"]


def test_atomic_path_without_a_file_is_an_error(tmp_path):
    path = tmp_path / "a.png"
    path.write_bytes(b"old")
    with pytest.raises(FileNotFoundError, match="a.png"), atomic_path(path):
        pass  # e.g. a library that failed without saying so
    assert path.read_bytes() == b"old"


# --- folders --------------------------------------------------------------------------------
def test_folder_writer_creates_and_replaces(tmp_path):
    path = tmp_path / "scene"
    with atomic_folder(path) as tmp:
        assert not path.exists() and tmp.is_dir() and tmp.parent == tmp_path
        (tmp / "old.txt").write_text("old")
    with atomic_folder(path) as tmp:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "new.txt").write_text("new")
    assert _names(path) == ["sub"] and (path / "sub" / "new.txt").read_text() == "new"
    assert _names(tmp_path) == ["scene"]


def test_an_error_while_building_a_folder_keeps_the_old_one(tmp_path):
    path = tmp_path / "scene"
    path.mkdir()
    (path / "a.txt").write_text("old")
    with pytest.raises(Boom), atomic_folder(path) as tmp:
        (tmp / "a.txt").write_text("half")
        raise Boom
    assert _names(path) == ["a.txt"] and (path / "a.txt").read_text() == "old"
    assert _names(tmp_path) == ["scene"]


def test_a_full_disk_while_building_a_folder_keeps_the_old_one(tmp_path, full_disk):
    path = tmp_path / "scene"
    path.mkdir()
    (path / "a.txt").write_text("old")
    with pytest.raises(OSError, match="No space"), atomic_folder(path) as tmp:
        (tmp / "a.txt").write_text("new")
    assert (path / "a.txt").read_text() == "old"
    assert _names(tmp_path) == ["scene"]


def test_creating_a_folder_someone_else_made_first_is_refused(tmp_path):
    path = tmp_path / "store.zarr"
    with pytest.raises(FileExistsError), atomic_folder(path, replace=False) as tmp:
        (tmp / "zarr.json").write_text("mine")
        path.mkdir()
        (path / "zarr.json").write_text("theirs")
    assert (path / "zarr.json").read_text() == "theirs"
    assert _names(tmp_path) == ["store.zarr"]


def test_remove_folder_and_leftovers(tmp_path):
    path = tmp_path / "done"
    (path / "infer").mkdir(parents=True)
    remove_folder(path)
    remove_folder(path)  # nothing left to remove: no error
    assert _names(tmp_path) == []
    (tmp_path / ".scene.partial-0123").mkdir()      # what a killed build leaves
    (tmp_path / ".scene.partial-0123" / "a.txt").write_text("half")
    (tmp_path / ".other.partial-0123").mkdir()
    (tmp_path / "scene").mkdir()
    remove_leftovers(tmp_path / "scene")
    assert _names(tmp_path) == [".other.partial-0123", "scene"]


# --- call sites -----------------------------------------------------------------------------
def test_write_image_writes_the_image_or_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "view.png"
    rgb = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    pipeline.image_io.write_image(path, rgb)
    assert np.array_equal(cv2.imread(str(path))[..., ::-1], rgb)

    imwrite = cv2.imwrite

    def torn_imwrite(name, image, params=()):  # dies half-way through the file
        assert name.endswith(".png")            # OpenCV picks the format from the suffix
        imwrite(name, image, params)
        with open(name, "r+b") as f:
            f.truncate(20)
        raise Boom

    monkeypatch.setattr(pipeline.image_io.cv2, "imwrite", torn_imwrite)
    with pytest.raises(Boom):
        pipeline.image_io.write_image(path, 255 - rgb)
    monkeypatch.setattr(pipeline.image_io.cv2, "imwrite", lambda *args: False)
    with pytest.raises(ValueError, match="view.png: cannot write"):
        pipeline.image_io.write_image(path, 255 - rgb)
    assert np.array_equal(cv2.imread(str(path))[..., ::-1], rgb)
    assert _names(tmp_path) == ["view.png"]


def test_cam_file_is_written_or_the_old_one_kept(tmp_path, monkeypatch):
    path = tmp_path / "00000000_cam.txt"
    cam_from_world, K = np.eye(4), np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    cam_from_world[:3, 3] = (1.0, -2.0, 3.5)
    write_cam_file(path, cam_from_world, K, 2.0, 10.0, 5)
    old = path.read_text()
    cam = read_cam_file(path)
    assert np.array_equal(cam.cam_from_world, cam_from_world) and np.array_equal(cam.K, K)
    assert (cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max) == (2.0, 2.0, 5, 10.0)

    def fsync(path):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(atomic, "_fsync", fsync)
    with pytest.raises(OSError, match="No space"):
        write_cam_file(path, cam_from_world, K, 3.0, 12.0, 5)
    assert path.read_text() == old
    assert _names(tmp_path) == ["00000000_cam.txt"]


def test_failed_synth_generation_leaves_the_cache_as_it_was(tmp_path, monkeypatch):
    import pipeline.synth
    from pipeline.training.data import synth_scene

    cache = tmp_path / "cache"
    folder = cache / "synth_000007_3v_32x24"
    (cache / f".{folder.name}.partial-0123").mkdir(parents=True)   # a killed earlier attempt

    def failing_synthesis(out, *args, **kwargs):
        (out / "cams").mkdir()
        (out / "cams" / "pair.txt").write_text("1\n")
        raise Boom

    monkeypatch.setattr(pipeline.synth, "synthesize_scene", failing_synthesis)
    with pytest.raises(Boom):
        synth_scene(cache, 7, 3, (32, 24), None)
    assert _names(cache) == []
