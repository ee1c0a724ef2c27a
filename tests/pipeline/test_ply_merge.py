"""Streaming PLY concatenation: the merged file reads back as the inputs in order."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.io.ply import PlyCloud, read_ply, write_ply
from pipeline.io.ply_merge import merge_ply_files, read_ply_header


def _cloud(n: int, seed: int) -> PlyCloud:
    rng = np.random.default_rng(seed)
    return PlyCloud(points=rng.normal(size=(n, 3)) * 1e5,
                    colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
                    attributes={"c_geo": rng.random(n).astype(np.float32),
                                "num_consistent": rng.integers(0, 9, n).astype(np.int32)})


def test_merge_concatenates_in_order_and_skips_empty_inputs(tmp_path):
    clouds = [_cloud(40, 0), _cloud(0, 1), _cloud(7, 2)]
    paths = [tmp_path / f"t{i}.ply" for i in range(3)]
    for path, cloud in zip(paths, clouds):
        write_ply(path, cloud)
    assert merge_ply_files(paths, tmp_path / "merged.ply", block_bytes=64) == 47
    merged = read_ply(tmp_path / "merged.ply")
    np.testing.assert_array_equal(merged.points, np.concatenate([c.points for c in clouds]))
    np.testing.assert_array_equal(merged.colors, np.concatenate([c.colors for c in clouds]))
    for name in ("c_geo", "num_consistent"):
        np.testing.assert_array_equal(merged.attributes[name],
                                      np.concatenate([c.attributes[name] for c in clouds]))
    assert read_ply_header(tmp_path / "merged.ply").count == 47
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_merge_refuses_other_layouts_and_truncated_files(tmp_path):
    write_ply(tmp_path / "a.ply", _cloud(5, 0))
    write_ply(tmp_path / "b.ply", PlyCloud(points=np.zeros((3, 3))))
    with pytest.raises(ValueError, match="differ"):
        merge_ply_files([tmp_path / "a.ply", tmp_path / "b.ply"], tmp_path / "m.ply")
    data = (tmp_path / "a.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[:-5])
    with pytest.raises(ValueError, match="truncated"):
        read_ply_header(tmp_path / "cut.ply")
    assert not (tmp_path / "m.ply").exists()
    assert merge_ply_files([], tmp_path / "none.ply") == 0
    assert read_ply_header(tmp_path / "none.ply").count == 0
