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
