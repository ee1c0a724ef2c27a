"""Reading many cam files at once gives what reading each gives, and the same errors."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.io.mvsnet_cam import read_cam_file, read_cam_files, write_cam_file


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])


def _cams(folder, n: int = 6) -> list:
    """``n`` cam files in the layouts MVSNet users write: ``write_cam_file``'s, two or three
    depth numbers, and one with extra blank lines and upper-case keywords."""
    paths = []
    for k in range(n):
        ext = np.eye(4)
        ext[:3, :3] = _rotation(0.3 * k + 0.1)
        ext[:3, 3] = [k * 1.5, -2.25 * k, 100.0 + k / 3]
        K = np.array([[400.0 + k, 0.0, 160.5], [0.0, 401.0, 120.25], [0.0, 0.0, 1.0]])
        path = folder / f"{k:08d}_cam.txt"
        write_cam_file(path, ext, K, 80.0 + k, 120.0 + k / 7, depth_num=64 + k)
        paths.append(path)
    lines = paths[1].read_text().splitlines()
    lines[11] = " ".join(lines[11].split()[:2])          # DEPTH_MIN DEPTH_INTERVAL
    paths[1].write_text("\n".join(lines) + "\n")
    lines = paths[2].read_text().splitlines()
    lines[11] = " ".join(lines[11].split()[:2] + ["64.5"])   # a DEPTH_NUM to round
    paths[2].write_text("\n".join(lines) + "\n")
    lines = paths[3].read_text().splitlines()
    paths[3].write_text("\n\nEXTRINSIC\n" + "\n".join(lines[1:6]) + "\n\n  INTRINSIC  \n"
                        + "\n".join(lines[7:]) + "\n\n")
    return paths


def test_many_cam_files_read_as_each_alone(tmp_path, monkeypatch):
    import pipeline.io.mvsnet_cam as cam_io

    paths = _cams(tmp_path)
    alone_reads = []
    monkeypatch.setattr(cam_io, "read_cam_file",
                        lambda p: alone_reads.append(p.name) or read_cam_file(p))
    cam_io.read_cam_files(paths)
    assert alone_reads == ["00000003_cam.txt"]   # only the file not in the usual layout
    monkeypatch.undo()
    for alone, together in zip([read_cam_file(p) for p in paths], read_cam_files(paths)):
        assert np.array_equal(alone.cam_from_world, together.cam_from_world)
        assert np.array_equal(alone.K, together.K)
        assert (alone.depth_min, alone.depth_interval, alone.depth_num, alone.depth_max) == \
            (together.depth_min, together.depth_interval, together.depth_num, together.depth_max)
        assert type(alone.depth_num) is type(together.depth_num) is int
    assert read_cam_files(paths)[1].depth_num == 192    # the default when absent
    assert read_cam_files(paths)[2].depth_num == 64     # 64.5 rounds to even, as alone


@pytest.mark.parametrize("line, value, words", [
    (2, "0 0 0 7", ["line 2", "rotation"]),
    (8, "0 0 160.5", ["line 8", "fx = 0"]),
    (4, "0 0 1 nan", ["line 4", "nan", "finite"]),
    (12, "80 -1 64 60", ["0 < min < max"]),
])
def test_a_bad_camera_among_many_is_named_as_when_read_alone(tmp_path, line, value, words):
    paths = _cams(tmp_path)
    lines = paths[4].read_text().splitlines()
    lines[line - 1] = value
    paths[4].write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as alone:
        read_cam_file(paths[4])
    with pytest.raises(ValueError) as together:
        read_cam_files(paths)
    assert str(together.value) == str(alone.value)
    assert "00000004_cam.txt" in str(together.value)
    for word in words:
        assert word in str(together.value)
