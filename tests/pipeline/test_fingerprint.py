"""Fingerprints change exactly when an input a result depends on changes."""

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.fingerprint import config_fingerprint, file_fingerprint, scene_fingerprint
from pipeline.scene import Scene, View


def _scene(root="/data/a", **change):
    views = []
    for i in range(3):
        T = np.eye(4)
        T[:3, 3] = [0.1 * i, -0.2, 1.0 / 3.0]
        fields = dict(name=f"{i:08d}", image_path=Path(root) / f"{i:08d}.jpg", width=64, height=48,
                      K=np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]), cam_from_world=T,
                      depth_min=0.5, depth_max=10.0,
                      neighbors=tuple((j, 1.0 / (1 + j)) for j in range(3) if j != i))
        if i == 1:
            fields.update(change)
        views.append(View(**fields))
    return Scene(Path(root), "mvsnet", tuple(views))


def test_scene_fingerprint_is_stable_and_ignores_what_results_do_not_depend_on():
    base = scene_fingerprint(_scene())
    assert len(base) == 64 and base == scene_fingerprint(_scene())
    assert scene_fingerprint(_scene(root="/mnt/moved")) == base
    T = np.eye(4)
    T[:3, 3] = np.nextafter(np.array([0.1, -0.2, 1.0 / 3.0]), 1.0)  # last-bit differences
    assert scene_fingerprint(_scene(cam_from_world=T)) == base
    assert scene_fingerprint(_scene(neighbors=((0, 0.9), (2, 0.1)))) == base  # scores only


@pytest.mark.parametrize("change", [
    dict(cam_from_world=np.diag([1.0, 1.0, 1.0, 1.0])),
    dict(K=np.array([[50.0001, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])),
    dict(width=65),
    dict(depth_max=10.001),
    dict(depth_min=None),
    dict(neighbors=((2, 0.5), (0, 1.0))),  # ranking changed
    dict(name="renamed"),
])
def test_scene_fingerprint_sees_changes(change):
    assert scene_fingerprint(_scene(**change)) != scene_fingerprint(_scene())


def test_file_fingerprint_is_the_sha256_of_the_bytes(tmp_path):
    path = tmp_path / "model.pt"
    path.write_bytes(b"abc")
    assert file_fingerprint(path) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    data = np.random.default_rng(0).bytes(3 * 1024 + 17)
    path.write_bytes(data)
    assert file_fingerprint(path, block_bytes=1024) == hashlib.sha256(data).hexdigest()
    with pytest.raises(FileNotFoundError, match="no file"):
        file_fingerprint(tmp_path / "missing.pt")


@dataclass(frozen=True)
class _Section:
    prob_min: float = 0.4
    views: tuple[int, ...] = (3, 5)


def test_config_fingerprint_is_canonical():
    a = config_fingerprint({"prob_min": 0.4, "views": [3, 5], "nested": {"x": 1, "y": None}})
    assert a == config_fingerprint({"nested": {"y": None, "x": 1}, "views": (3, 5), "prob_min": 0.4})
    assert config_fingerprint(_Section()) == config_fingerprint({"prob_min": 0.4, "views": [3, 5]})
    assert config_fingerprint(_Section(prob_min=0.41)) != config_fingerprint(_Section())
    assert config_fingerprint({"x": 0.0}) == config_fingerprint({"x": -0.0})
    assert config_fingerprint({"x": 1}) != config_fingerprint({"x": True})
    with pytest.raises(TypeError, match="nested.f"):
        config_fingerprint({"nested": {"f": object()}})
