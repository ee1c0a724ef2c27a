"""Broken and unusual inputs through the CLI: an exit status, one line naming the file, field or
flag with what was found and what was expected, no traceback, and nothing in OUT changed.

Each scene case breaks a copy of the run tests' survey and runs ``d2hc run`` (or ``info``)
against a copy of a finished run folder, whose files must come out byte for byte the same.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.cli import main

# one torch thread: the suite runs in two processes on two cores, and two threads each then
# stall at every parallel region (a full-disk test took 38 s instead of 3.5 s)
FAST = ["--scheduler", "synchronous", "--no-progress", "--set", "model.estimator=planesweep",
        "--set", "model.depth.num_depths=8", "--set", "model.torch_threads=1"]


@pytest.fixture(scope="module")
def finished_run(run_scene, tmp_path_factory):
    """A completed run folder of ``run_scene`` (synchronous, plane sweep)."""
    out = tmp_path_factory.mktemp("finished") / "out"
    assert main(["run", str(run_scene[0]), str(out), *FAST]) == 0
    return out


def snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines()
           if line.strip() and "USDT" not in line]
    assert not any("Traceback" in line for line in err), err
    errors = [line for line in err if ": error: " in line or ": crashed: " in line]
    assert len(errors) == 1, err
    return errors[0]


def refused_untouched(source: Path, finished: Path, breaker, keywords, tmp_path, capsys) -> Path:
    """Copy ``source`` and its finished run folder, break the copy with ``breaker``: ``d2hc run``
    must exit 2 with one line holding every keyword and leave the run folder as it was.
    Returns the broken scene."""
    scene, out = tmp_path / "scene", tmp_path / "out"
    shutil.copytree(source, scene)
    shutil.copytree(finished, out)
    breaker(scene)
    before = snapshot(out)
    assert main(["run", str(scene), str(out), *FAST]) == 2
    line = one_error_line(capsys)
    assert all(word in line for word in keywords), line
    assert snapshot(out) == before
    return scene


# --- scene files ----------------------------------------------------------------------------
def _cam(scene: Path, view: int) -> Path:
    return scene / "cams" / f"{view:08d}_cam.txt"


def _edit_line(path: Path, index: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[index] = text
    path.write_text("\n".join(lines) + "\n")


def _pair_entry(scene: Path, view_line: int, edit) -> None:
    """Apply ``edit`` to the token list of the source line of the ``view_line``-th entry."""
    path = scene / "cams" / "pair.txt"
    lines = path.read_text().splitlines()
    tokens = lines[2 + 2 * view_line].split()
    lines[2 + 2 * view_line] = " ".join(edit(tokens))
    path.write_text("\n".join(lines) + "\n")


def nan_in_extrinsic(scene):
    _edit_line(_cam(scene, 1), 1, "nan 0 0 0")


def inf_in_intrinsic(scene):
    path = _cam(scene, 2)
    at = path.read_text().splitlines().index("intrinsic")
    _edit_line(path, at + 1, "inf 0 63.5")


def zero_focal(scene):
    path = _cam(scene, 1)
    at = path.read_text().splitlines().index("intrinsic")
    row = path.read_text().splitlines()[at + 1].split()
    _edit_line(path, at + 1, " ".join(["0"] + row[1:]))


def singular_rotation(scene):
    row = _cam(scene, 3).read_text().splitlines()[1].split()
    _edit_line(_cam(scene, 3), 1, " ".join(["0", "0", "0", row[3]]))


def extrinsic_bad_last_row(scene):
    _edit_line(_cam(scene, 0), 4, "0 0 1 1")


def missing_intrinsic_line(scene):
    path = _cam(scene, 4)
    path.write_text(path.read_text().replace("intrinsic", "intrinsics"))


def intrinsics_of_a_larger_image(scene):
    path = _cam(scene, 3)
    lines = path.read_text().splitlines()
    at = lines.index("intrinsic")
    for row in (at + 1, at + 2):
        lines[row] = " ".join(f"{3 * float(x):g}" for x in lines[row].split())
    path.write_text("\n".join(lines) + "\n")


def inverted_depth_range(scene):
    path = _cam(scene, 2)
    lines = path.read_text().splitlines()
    lines[11] = "80 -0.1 128 40"
    path.write_text("\n".join(lines) + "\n")


def missing_cam_file(scene):
    _cam(scene, 5).unlink()


def pair_self_reference(scene):
    _pair_entry(scene, 0, lambda t: [t[0], "0"] + t[2:])


def pair_repeated_source(scene):
    _pair_entry(scene, 1, lambda t: t[:3] + [t[1]] + t[4:])


def pair_id_out_of_range(scene):
    _pair_entry(scene, 2, lambda t: [t[0], "99"] + t[2:])


def pair_malformed(scene):
    path = scene / "cams" / "pair.txt"
    path.write_text(path.read_text().replace("\n", " ", 3)[:-40])


def pair_entry_twice(scene):
    path = scene / "cams" / "pair.txt"
    lines = path.read_text().splitlines()
    lines[3] = lines[1]                      # view 1's entry now says view 0
    path.write_text("\n".join(lines) + "\n")


def image_resized(scene):
    import cv2
    path = scene / "blended_images" / "00000003.jpg"
    cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (160, 120)))


def image_not_an_integer_name(scene):
    (scene / "blended_images" / "00000003.jpg").rename(scene / "blended_images" / "view3.jpg")


def view_name_escaping(scene):
    (scene / "view_names.json").write_text(json.dumps({"00000002": "../../escaped"}))


def view_names_not_an_object(scene):
    (scene / "view_names.json").write_text("[1, 2]")


def text_instead_of_image(scene):
    (scene / "blended_images" / "00000004.jpg").write_text("not an image")


def no_images(scene):
    for p in (scene / "blended_images").iterdir():
        p.unlink()


def no_layout(scene):
    shutil.rmtree(scene / "cams")


SCENE_CASES = {
    "nan in extrinsic": (nan_in_extrinsic, ["00000001_cam.txt line 2", "nan", "finite"]),
    "inf in intrinsic": (inf_in_intrinsic, ["00000002_cam.txt line 8", "inf", "finite"]),
    "zero focal length": (zero_focal, ["00000001_cam.txt line 8", "fx = 0", "> 0"]),
    "singular rotation": (singular_rotation, ["00000003_cam.txt line 2", "rotation"]),
    "extrinsic last row": (extrinsic_bad_last_row, ["00000000_cam.txt", "last row", "0 0 0 1"]),
    "missing intrinsic line": (missing_intrinsic_line, ["00000004_cam.txt", "'intrinsic'"]),
    "K of a larger image": (intrinsics_of_a_larger_image,
                            ["00000003_cam.txt", "principal point", "outside the 128x96"]),
    "inverted depth range": (inverted_depth_range, ["00000002_cam.txt", "0 < min < max"]),
    "missing cam file": (missing_cam_file, ["no cam file", "00000005.jpg"]),
    "pair self-reference": (pair_self_reference, ["pair.txt", "view 0 itself"]),
    "pair repeated source": (pair_repeated_source, ["pair.txt", "twice"]),
    "pair id out of range": (pair_id_out_of_range, ["pair.txt", "view id 99", "no image"]),
    "pair malformed": (pair_malformed, ["pair.txt", "malformed"]),
    "pair entry twice": (pair_entry_twice, ["pair.txt", "two entries"]),
    "image size differs": (image_resized, ["00000003", "160x120", "max_size_px"]),
    "image not an integer id": (image_not_an_integer_name, ["view3.jpg", "integer id"]),
    "view name escapes": (view_name_escaping, ["view_names.json", "../../escaped", "plain file"]),
    "view names not an object": (view_names_not_an_object, ["view_names.json", "JSON object"]),
    "text instead of an image": (text_instead_of_image, ["00000004.jpg", "image header"]),
    "no images": (no_images, ["blended_images", "no images"]),
    "no known layout": (no_layout, ["no known scene layout"]),
}

# ``info`` only inspects: mixed image sizes are listed, not refused.
INFO_LISTS = {"image size differs": "160x120"}


@pytest.mark.parametrize("case", list(SCENE_CASES))
def test_a_broken_scene_is_refused_and_the_run_folder_is_untouched(case, run_scene, finished_run,
                                                                   tmp_path, capsys):
    breaker, keywords = SCENE_CASES[case]
    scene = refused_untouched(run_scene[0], finished_run, breaker, keywords, tmp_path, capsys)
    if case in INFO_LISTS:                           # info reports it instead of refusing
        assert main(["info", str(scene)]) == 0
        assert INFO_LISTS[case] in capsys.readouterr().out
    else:                                            # info says the same
        assert main(["info", str(scene)]) == 2
        assert keywords[0] in one_error_line(capsys)


# --- COLMAP models -------------------------------------------------------------------------
PINHOLE_CAMERA = {1: ("PINHOLE", 120, 96, [100.0, 104.0, 60.5, 48.25])}


def _colmap_scene(root: Path, cameras=PINHOLE_CAMERA, names=None, fmt="bin") -> Path:
    from test_readers_colmap import _build_model
    _build_model(root / "sparse", root / "images", cameras, [1, 1, 1, 1], fmt, names=names)
    return root


@pytest.fixture(scope="module")
def colmap_run(tmp_path_factory):
    """(a 4-image COLMAP scene, a finished run folder of it)."""
    base = tmp_path_factory.mktemp("colmap")
    scene = _colmap_scene(base / "scene")
    assert main(["run", str(scene), str(base / "out"), *FAST]) == 0
    return scene, base / "out"


def no_registered_images(scene):
    import pycolmap
    rec = pycolmap.Reconstruction(str(scene / "sparse"))
    for image_id in list(rec.images):
        rec.deregister_frame(rec.images[image_id].frame_id)
    rec.write_binary(str(scene / "sparse"))


def registered_image_missing(scene):
    (scene / "images" / "img2.png").unlink()


def _rename_image(scene, new_name):
    import pycolmap
    rec = pycolmap.Reconstruction(str(scene / "sparse"))
    image = next(img for img in rec.images.values() if img.name == "img2.png")
    image.name = new_name
    rec.write_binary(str(scene / "sparse"))


def image_name_with_dotdot(scene):
    _rename_image(scene, "../../outside.png")


def image_name_absolute(scene):
    _rename_image(scene, "/etc/hostname")


def unknown_camera_model(scene):
    shutil.rmtree(scene / "sparse")
    _colmap_scene(scene, fmt="txt")
    path = scene / "sparse" / "cameras.txt"
    path.write_text(path.read_text().replace("PINHOLE", "MY_LENS"))


def non_perspective_camera(scene):
    shutil.rmtree(scene / "sparse")
    _colmap_scene(scene, cameras={1: ("EQUIRECTANGULAR", 120, 96, [120.0, 96.0])})


def stale_txt_model_beside_bin(scene):
    from test_readers_colmap import _build_model
    _build_model(scene / "sparse", scene / "stale_images", PINHOLE_CAMERA, [1, 1, 1], "txt")


def txt_model_with_other_intrinsics(scene):
    from test_readers_colmap import _build_model
    other = {1: ("PINHOLE", 120, 96, [100.0, 104.0, 60.5, 40.0])}
    _build_model(scene / "txt", scene / "stale_images", other, [1, 1, 1, 1], "txt")
    for path in (scene / "txt").iterdir():
        shutil.copy(path, scene / "sparse" / path.name)


COLMAP_CASES = {
    "no registered images": (no_registered_images, ["sparse", "no registered images"]),
    "registered image missing": (registered_image_missing, ["images", "'img2.png'", "not there"]),
    "image name with ..": (image_name_with_dotdot, ["'../../outside.png'", "outside the image"]),
    "absolute image name": (image_name_absolute, ["'/etc/hostname'", "outside the image"]),
    "unknown camera model": (unknown_camera_model, ["cameras.txt line", "'MY_LENS'", "expected"]),
    "non-perspective camera": (non_perspective_camera, ["EQUIRECTANGULAR", "perspective"]),
    "stale .txt beside .bin": (stale_txt_model_beside_bin, ["sparse", ".bin and .txt", "4 and 3"]),
    ".txt with other intrinsics": (txt_model_with_other_intrinsics,
                                   ["disagree on camera 1", "48.25", "40"]),
}


@pytest.mark.parametrize("case", list(COLMAP_CASES))
def test_a_broken_colmap_model_is_refused_and_the_run_folder_is_untouched(case, colmap_run,
                                                                          tmp_path, capsys):
    breaker, keywords = COLMAP_CASES[case]
    scene = refused_untouched(*colmap_run, breaker, keywords, tmp_path, capsys)
    assert main(["info", str(scene)]) == 2
    assert keywords[1] in one_error_line(capsys)
    assert not (tmp_path / "outside.png").exists()


def test_info_on_a_distorted_model_reports_it_without_a_work_dir(tmp_path, capsys):
    """The most common real input: ``info`` inspects it and says that ``run`` undistorts it."""
    scene = _colmap_scene(tmp_path / "scene",
                          cameras={1: ("OPENCV", 120, 96, [100.0, 104.0, 60.5, 48.25,
                                                           -0.05, 0.01, 0.0, 0.0])})
    assert main(["info", str(scene)]) == 0
    out = capsys.readouterr().out
    assert "OPENCV" in out and "4 registered images" in out and "undistort" in out
    assert not (scene / "undistorted").exists() and not (tmp_path / "work").exists()


# --- command line and config ----------------------------------------------------------------
USAGE_CASES = {
    "workers 0": (["--workers", "0"], ["--workers", ">= 1"]),
    "threads per worker 0": (["--threads-per-worker", "0"], ["--threads-per-worker", ">= 1"]),
    "adapt reversed": (["--adapt", "3:1"], ["--adapt", "MIN <= MAX"]),
    "unknown config key": (["--set", "model.num_depths=8"], ["model.num_depths", "unknown key"]),
    "bad config value": (["--set", "model.num_source_views=0"], ["num_source_views", ">= 1"]),
    "bad config choice": (["--set", "filter.check=strict"], ["filter.check"]),
    "restart from unknown stage": (["--restart-from", "polish"], ["--restart-from"]),
    "connect timeout 0": (["--set", "cluster.connect_timeout_s=0"], ["connect_timeout_s", "> 0"]),
}


@pytest.mark.parametrize("case", list(USAGE_CASES))
def test_bad_flags_and_config_values_are_usage_errors(case, run_scene, finished_run, tmp_path,
                                                      capsys):
    extra, keywords = USAGE_CASES[case]
    out = tmp_path / "out"
    shutil.copytree(finished_run, out)
    before = snapshot(out)
    try:
        status = main(["run", str(run_scene[0]), str(out), *FAST, *extra])
    except SystemExit as exit_:            # argparse's own usage errors
        status = exit_.code
    assert status == 2
    err = capsys.readouterr().err
    last = [line for line in err.splitlines() if line.strip()][-1]
    assert "Traceback" not in err and all(word in last for word in keywords), err
    assert snapshot(out) == before


def test_a_config_file_that_is_missing_or_has_unknown_keys(run_scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(run_scene[0]), str(out), "--config", str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml" in one_error_line(capsys)
    config = tmp_path / "bad.yaml"
    config.write_text("model:\n  estimatr: network\n")
    assert main(["run", str(run_scene[0]), str(out), "--config", str(config)]) == 2
    line = one_error_line(capsys)
    assert "estimatr" in line and not out.exists()


def test_an_unreachable_scheduler_fails_within_the_timeout(run_scene, tmp_path, capsys):
    import time
    start = time.perf_counter()
    status = main(["run", str(run_scene[0]), str(tmp_path / "out"), "--scheduler",
                   "tcp://127.0.0.1:9", "--set", "cluster.connect_timeout_s=2", "--no-progress"])
    assert status == 2 and time.perf_counter() - start < 15
    line = one_error_line(capsys)
    assert "tcp://127.0.0.1:9" in line and "no Dask scheduler answered within 2 s" in line


# --- run folders and disks ------------------------------------------------------------------
def test_out_that_is_a_file_is_refused(run_scene, tmp_path, capsys):
    out = tmp_path / "out.txt"
    out.write_text("keep me")
    assert main(["run", str(run_scene[0]), str(out), *FAST]) == 2
    assert "is a file" in one_error_line(capsys) and out.read_text() == "keep me"


def test_out_inside_a_file_is_refused(run_scene, tmp_path, capsys):
    (tmp_path / "plain").write_text("x")
    assert main(["run", str(run_scene[0]), str(tmp_path / "plain" / "out"), *FAST]) == 2
    assert "is a file" in one_error_line(capsys)


@pytest.fixture
def mounted(tmp_path):
    """Mount a tmpfs: ``mounted(size, readonly)`` -> its folder; unmounted after the test."""
    mounts = []

    def mount(size: str, readonly: bool = False) -> Path:
        folder = tmp_path / f"mnt{len(mounts)}"
        folder.mkdir()
        options = f"size={size}" + (",ro" if readonly else "")
        subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)], check=True)
        mounts.append(folder)
        return folder

    yield mount
    for folder in reversed(mounts):       # lazily if a file there is still open
        if subprocess.run(["umount", str(folder)], capture_output=True).returncode:
            subprocess.run(["umount", "-l", str(folder)], check=False)


def test_read_only_out_is_refused(run_scene, mounted, capsys):
    folder = mounted("1m", readonly=True)
    assert main(["run", str(run_scene[0]), str(folder / "out"), *FAST]) == 2
    line = one_error_line(capsys)
    assert "read-only file system" in line and str(folder) in line


@pytest.mark.parametrize("room", [0.2, 0.5, 0.8])
def test_a_full_disk_stops_the_run_and_it_resumes_once_space_is_freed(room, run_scene, finished_run,
                                                                       mounted, capsys):
    """The disk fills during the run: one line naming OUT, its mount and the space needed, no
    torn file trusted afterwards: after freeing space the same command completes, with the
    cloud of an undisturbed run."""
    folder = mounted("24m")
    filler = folder / "filler"
    free = shutil.disk_usage(folder).free
    pages = sum(-(-p.stat().st_size // 4096) * 4096 for p in finished_run.rglob("*")
                if p.is_file())
    filler.write_bytes(b"\0" * (free - int(room * pages)))    # room for part of a finished run
    out = folder / "out"
    assert main(["run", str(run_scene[0]), str(out), *FAST]) == 2
    line = one_error_line(capsys)
    assert f"OUT {out} on {folder}" in line and "no space left" in line and "needs about" in line
    filler.unlink()
    assert main(["run", str(run_scene[0]), str(out), *FAST]) == 0
    assert (out / "merged.ply").read_bytes() == (finished_run / "merged.ply").read_bytes()


@pytest.mark.parametrize("views, words", [
    (6, ["store.zarr", "6 views", "new output folder"]),     # another shape of store
    (8, ["--restart-from", "stale"]),                        # same shape, other cameras and images
])
def test_a_run_folder_of_another_scene_is_refused_untouched(views, words, run_scene, finished_run,
                                                            tmp_path, capsys):
    from pipeline.synth import synthesize_scene
    other = synthesize_scene(tmp_path / "other", views, size=(128, 96), seed=2)
    out = tmp_path / "out"
    shutil.copytree(finished_run, out)
    before = snapshot(out)
    assert main(["run", str(other), str(out), *FAST]) == 2
    line = one_error_line(capsys)
    assert all(word in line for word in words), line
    assert snapshot(out) == before


def test_a_run_folder_in_use_is_refused(run_scene, finished_run, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(finished_run, out)
    state = json.loads((out / "run.json").read_text())
    state.update({"state": "running", "pid": os.getpid()})
    (out / "run.json").write_text(json.dumps(state))
    before = snapshot(out)
    assert main(["run", str(run_scene[0]), str(out), *FAST]) == 2
    assert "in use by another d2hc run" in one_error_line(capsys)
    assert snapshot(out) == before


# --- images: the view fails (exit 3), the rest completes --------------------------------------
@pytest.mark.parametrize("keep", [lambda n: n * 2 // 3, lambda n: n - 2],
                         ids=["cut at two thirds", "no end marker"])
def test_a_corrupt_image_fails_its_views_and_status_lists_it(keep, run_scene, tmp_path, capsys):
    words = "truncated or corrupt"
    scene = tmp_path / "scene"
    shutil.copytree(run_scene[0], scene)
    path = scene / "blended_images" / "00000006.jpg"
    data = path.read_bytes()
    path.write_bytes(data[:keep(len(data))])
    out = tmp_path / "out"
    assert main(["run", str(scene), str(out), *FAST]) == 3
    capsys.readouterr()
    assert main(["status", str(out)]) == 3
    status = capsys.readouterr().out
    assert "infer 00000006" in status and "00000006.jpg" in status and words in status


@pytest.mark.parametrize("kind", ["gray", "gray16", "rgba", "rgb16"])
def test_gray_16_bit_and_rgba_images_read_as_8_bit_rgb(kind, tmp_path):
    import cv2
    from pipeline.image_io import decode_rgb
    rgb = np.random.default_rng(0).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    gray = rgb[..., 0]
    pixels = {"gray": gray, "gray16": gray.astype(np.uint16) * 257,
              "rgba": np.dstack([rgb[..., ::-1], np.full_like(gray, 7)]),
              "rgb16": rgb[..., ::-1].astype(np.uint16) * 257}[kind]
    path = tmp_path / f"{kind}.png"
    cv2.imwrite(str(path), pixels)
    got = decode_rgb(path)
    expected = np.repeat(gray[..., None], 3, axis=2) if kind.startswith("gray") else rgb
    assert got.dtype == np.uint8 and got.shape == (12, 16, 3)
    np.testing.assert_array_equal(got, expected)


# --- checkpoints ---------------------------------------------------------------------------
def test_missing_garbage_and_code_carrying_checkpoints(run_scene, tmp_path, capsys):
    scene = str(run_scene[0])
    depth = ["depth", scene, "--view", "00000001", "--out", str(tmp_path / "d")]
    assert main(depth + ["--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "none.pt" in one_error_line(capsys)
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    assert main(depth + ["--checkpoint", str(tmp_path / "garbage.pt")]) == 2
    assert "not a loadable checkpoint" in one_error_line(capsys)
    marker = tmp_path / "payload-ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    torch.save({"model": Payload()}, tmp_path / "evil.pt")
    assert main(depth + ["--checkpoint", str(tmp_path / "evil.pt")]) == 2
    assert "refused" in one_error_line(capsys) and not marker.exists()


def test_an_unknown_view_name(run_scene, tmp_path, capsys):
    assert main(["depth", str(run_scene[0]), "--view", "nope", "--out", str(tmp_path)]) == 2
    assert "nope" in one_error_line(capsys)


def test_a_view_with_no_sources_fails_alone_and_status_says_why(run_scene, tmp_path, capsys):
    scene = tmp_path / "scene"
    shutil.copytree(run_scene[0], scene)
    path = scene / "cams" / "pair.txt"
    lines = path.read_text().splitlines()
    lines[2] = "0"                                   # view 0: no source views
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["run", str(scene), str(out), *FAST]) == 3
    capsys.readouterr()
    assert main(["status", str(out)]) == 3
    status = capsys.readouterr().out
    assert "infer 00000000" in status and "no source views" in status
    assert (out / "merged.ply").is_file()            # the other views completed


def test_the_space_warning_counts_what_the_folder_holds_already(mounted):
    """A resumed run needs only what it has not written: no warning while the free space
    covers the rest, one naming OUT once it does not."""
    import logging

    from pipeline.disk import warn_if_short_of_space

    out = mounted("2m") / "out"
    out.mkdir()
    (out / "written").write_bytes(b"\1" * (1 << 20))
    free = shutil.disk_usage(out).free
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    log = logging.getLogger("test_space_warning")
    log.addHandler(handler)
    try:
        warn_if_short_of_space(out, free + (1 << 20) - 4096, log)    # the rest fits
        assert records == []
        warn_if_short_of_space(out, free + (1 << 20) + (1 << 19), log)
        assert len(records) == 1 and str(out) in records[0].getMessage()
    finally:
        log.removeHandler(handler)
