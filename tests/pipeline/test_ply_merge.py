"""Streaming PLY merge: concatenated, the merged file reads back as the inputs in order; with
merge keys, as the whole cloud in key order however it was split."""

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


@pytest.mark.parametrize("block_bytes", [64, 1 << 20])
def test_merge_by_key_restores_the_order_of_any_split(tmp_path, block_bytes):
    whole = _cloud(1000, 3)
    keys = np.sort(np.random.default_rng(4).choice(10**9, 1000, replace=False)).astype(np.int64)
    part = np.random.default_rng(5).integers(0, 4, 1000)          # part 3 stays empty
    paths, part_keys = [], []
    for i in range(4):
        rows = np.flatnonzero(part == i)
        write_ply(tmp_path / f"p{i}.ply", PlyCloud(
            points=whole.points[rows], colors=whole.colors[rows],
            attributes={k: v[rows] for k, v in whole.attributes.items()}))
        paths.append(tmp_path / f"p{i}.ply")
        part_keys.append(keys[rows])
    write_ply(tmp_path / "whole.ply", whole)
    assert merge_ply_files(paths, tmp_path / "merged.ply", keys=part_keys,
                           block_bytes=block_bytes, comment="c") == 1000
    merge_ply_files([tmp_path / "whole.ply"], tmp_path / "one.ply", keys=[keys], comment="c")
    assert (tmp_path / "merged.ply").read_bytes() == (tmp_path / "one.ply").read_bytes()
    np.testing.assert_array_equal(read_ply(tmp_path / "merged.ply").points, whole.points)


def test_merge_by_key_refuses_keys_out_of_order(tmp_path):
    write_ply(tmp_path / "a.ply", _cloud(5, 0))
    with pytest.raises(ValueError, match="a.ply: its merge keys are not strictly ascending"):
        merge_ply_files([tmp_path / "a.ply"], tmp_path / "m.ply",
                        keys=[np.array([1, 2, 2, 3, 4], np.int64)])
    with pytest.raises(ValueError, match="5 vertices but 4 keys"):
        merge_ply_files([tmp_path / "a.ply"], tmp_path / "m.ply", keys=[np.arange(4)])
    assert not (tmp_path / "m.ply").exists()
