"""PLY round trips with colours, normals and confidence attributes."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.io.ply import PlyCloud, read_ply, write_ply


def test_round_trip_keeps_every_field_exactly(tmp_path):
    rng = np.random.default_rng(0)
    cloud = PlyCloud(points=rng.random((50, 3)) * 1e6 + 5e5,   # UTM-sized coordinates
                     colors=rng.integers(0, 256, (50, 3)).astype(np.uint8),
                     normals=rng.random((50, 3)).astype(np.float32),
                     attributes={"c_geo": rng.random(50).astype(np.float32),
                                 "num_consistent": rng.integers(0, 10, 50).astype(np.int32)})
    write_ply(tmp_path / "c.ply", cloud)
    back = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    np.testing.assert_array_equal(back.normals, cloud.normals)
    assert back.attributes.keys() == cloud.attributes.keys()
    for name, values in cloud.attributes.items():
        assert back.attributes[name].dtype == values.dtype
        np.testing.assert_array_equal(back.attributes[name], values)


def test_empty_cloud_round_trips(tmp_path):
    write_ply(tmp_path / "e.ply", PlyCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8),
                                           attributes={"c_geo": np.zeros(0, np.float32)}))
    back = read_ply(tmp_path / "e.ply")
    assert len(back) == 0 and back.points.shape == (0, 3)
    assert back.attributes["c_geo"].shape == (0,)


def test_bad_inputs_name_the_file_and_field(tmp_path):
    with pytest.raises(ValueError, match="colors"):
        write_ply(tmp_path / "x.ply", PlyCloud(np.zeros((3, 3)), np.zeros((3, 3))))
    with pytest.raises(ValueError, match="'c_geo'"):
        write_ply(tmp_path / "x.ply", PlyCloud(np.zeros((3, 3)), attributes={"c_geo": np.zeros(2)}))
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(ValueError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        read_ply(tmp_path / "missing.ply")


def _colmap_fused(path, points, normals, colors):
    """A PLY in COLMAP's ``fused.ply`` layout: float positions and normals, uchar colours."""
    record = np.empty(len(points), dtype=[(n, "<f4") for n in ("x", "y", "z", "nx", "ny", "nz")]
                      + [(n, "u1") for n in ("red", "green", "blue")])
    for i, n in enumerate("xyz"):
        record[n], record[f"n{n}"] = points[:, i], normals[:, i]
    for i, n in enumerate(("red", "green", "blue")):
        record[n] = colors[:, i]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property float {n}" for n in ("x", "y", "z", "nx", "ny", "nz")]
    header += [f"property uchar {n}" for n in ("red", "green", "blue")] + ["end_header", ""]
    path.write_bytes("\n".join(header).encode() + record.tobytes())


def test_the_numpy_reader_reads_what_open3d_reads(tmp_path):
    """Files in the binary layout are read without open3d; each field equals open3d's reading
    of the same file (ours, and COLMAP's fused.ply layout)."""
    from pipeline.io.ply import _read_with_open3d

    rng = np.random.default_rng(1)
    points, normals = rng.random((40, 3)) * 100, rng.random((40, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (40, 3)).astype(np.uint8)
    write_ply(tmp_path / "ours.ply", PlyCloud(points, colors, normals,
                                              {"c_geo": rng.random(40).astype(np.float32)}))
    _colmap_fused(tmp_path / "fused.ply", points, normals, colors)
    for name in ("ours.ply", "fused.ply"):
        fast, reference = read_ply(tmp_path / name), _read_with_open3d(tmp_path / name)
        for field in ("points", "colors", "normals"):
            got, expected = getattr(fast, field), getattr(reference, field)
            assert got.dtype == expected.dtype, (name, field)
            np.testing.assert_array_equal(got, expected, err_msg=f"{name} {field}")
        assert fast.attributes.keys() == reference.attributes.keys()
        for key, values in reference.attributes.items():
            np.testing.assert_array_equal(fast.attributes[key], values)


def test_an_ascii_ply_is_read_and_a_truncated_one_refused(tmp_path):
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                                    "property float y\nproperty float z\nend_header\n"
                                    "1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(read_ply(tmp_path / "a.ply").points, [[1, 2, 3], [4, 5, 6]])
    write_ply(tmp_path / "t.ply", PlyCloud(np.ones((10, 3))))
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-5])
    with pytest.raises(ValueError, match=r"t\.ply.*truncated"):
        read_ply(tmp_path / "t.ply")
