"""Arguments that would run and write products meaning something else than a user reads them as
are refused up front: exit 2, one line, no traceback, nothing written.

- a URL as OUT that is not object storage (``ftp://host/run`` would become the local folder
  ``./ftp:/host/run``; ``s3://`` URLs are run folders: ``test_object_storage.py``);
- ``scene.crs`` on a scene whose coordinates are not in that CRS (an SfM frame stamped with a
  UTM zone puts the survey thousands of kilometres away);
- OUT that is the scene folder itself;
- LocalCluster sizing flags beside ``--scheduler`` (they would be ignored).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.georef import check_scene_in_crs
from test_bad_inputs import FAST, _colmap_scene, one_error_line


def _entries(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("url", ["ftp://host/run", "file:///tmp/run"])
def test_a_url_as_out_is_refused_and_nothing_is_written(url, run_scene, tmp_path, monkeypatch,
                                                         capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(run_scene[0]), url, *FAST]) == 2
    line = one_error_line(capsys)
    assert url in line and "URL" in line, line
    assert _entries(tmp_path) == []                  # no ./ftp:/host/run


def test_a_utm_zone_on_a_scene_in_its_own_frame_is_refused(run_scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(run_scene[0]), str(out), *FAST, "--set", "scene.crs=EPSG:32617"]) == 2
    line = one_error_line(capsys)
    assert "EPSG:32617" in line and "UTM zone 17N" in line and "not in that CRS" in line, line
    assert not out.exists()


def test_a_refused_crs_leaves_no_undistorted_images_behind(tmp_path, capsys):
    """A distorted COLMAP model is undistorted into OUT/work while it is read; the refusal
    that follows removes the folder it made."""
    scene = _colmap_scene(tmp_path / "scene",
                          cameras={1: ("SIMPLE_RADIAL", 120, 96, [100.0, 60.0, 48.0, 0.01])})
    out = tmp_path / "out"
    assert main(["run", str(scene), str(out), *FAST, "--set", "scene.crs=EPSG:32632"]) == 2
    assert "not in that CRS" in one_error_line(capsys)
    assert not out.exists()


def test_the_crs_check_follows_the_area_of_use():
    """Exact cases: UTM 32N is used between 6 and 12 degrees east, north of the equator."""
    in_zone = np.array([[500_000.0, 5_000_000.0, 300.0], [501_000.0, 5_001_000.0, 300.0]])
    check_scene_in_crs(in_zone, "EPSG:32632")                       # 9 E, 45 N
    near_edge = np.array([[250_000.0, 5_000_000.0, 0.0]])             # 5.8 E: within the margin
    check_scene_in_crs(near_edge, "EPSG:32632")
    with pytest.raises(ValueError, match="1 of 2 camera centres"):  # 0.1 E: far outside
        check_scene_in_crs(np.array([[500_000.0, 5_000_000.0, 0.0],
                                     [-200_000.0, 5_000_000.0, 0.0]]), "EPSG:32632")
    with pytest.raises(ValueError, match="latitude"):               # the southern hemisphere
        check_scene_in_crs(np.array([[500_000.0, -100_000.0, 0.0]]), "EPSG:32632")  # 0.9 S
    custom = "+proj=tmerc +lat_0=0 +lon_0=9 +k=0.9996 +x_0=0 +y_0=0 +ellps=WGS84 +units=m"
    check_scene_in_crs(np.array([[0.0, 0.0, 0.0]]), custom)          # no area of use to check


def test_out_that_is_the_scene_folder_is_refused(run_scene, tmp_path, capsys):
    import shutil
    scene = tmp_path / "scene"
    shutil.copytree(run_scene[0], scene)
    before = _entries(scene)
    assert main(["run", str(scene), str(scene), *FAST]) == 2
    assert "is the scene folder" in one_error_line(capsys)
    assert _entries(scene) == before


@pytest.mark.parametrize("flags", [["--workers", "4"], ["--threads-per-worker", "2"]])
def test_local_cluster_flags_beside_a_scheduler_are_refused(flags, run_scene, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(run_scene[0]), str(out), "--scheduler", "tcp://127.0.0.1:1",
                 *flags]) == 2
    line = one_error_line(capsys)
    assert flags[0] in line and "--scheduler tcp://127.0.0.1:1" in line, line
    assert not out.exists()
