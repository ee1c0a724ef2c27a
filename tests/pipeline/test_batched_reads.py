"""Reading many views at once: ``RunStore.read_views`` against per-view reads, and the batched
read-back of a resume (``pipeline.stages.verify``) dropping exactly the damaged views."""

import numpy as np
import pytest

from pipeline.stages.records import RunContext
from pipeline.stages.registry import REGISTRY
from pipeline.stages.verify import verify_task, views_per_task
from pipeline.store import CorruptChunkError, RunStore

V, H, W = 8, 5, 7
FPS = {name: f"fp-{name}" for name in REGISTRY.fingerprint_names}


def _filled(tmp_path) -> RunStore:
    store = RunStore.create_or_open(tmp_path / "out", REGISTRY, V, H, W, FPS, {})
    rng = np.random.default_rng(0)
    for v in range(V):
        store.write_view("infer", v, depth=rng.uniform(1, 5, (H, W)).astype(np.float32),
                         prob=rng.uniform(0, 1, (H, W)).astype(np.float32))
    return store


def _flip_a_byte(path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_read_views_equals_reads_one_by_one(tmp_path):
    store = _filled(tmp_path)
    views = [6, 0, 3, 3, 7]
    np.testing.assert_array_equal(store.read_views("depth", views),
                                  np.stack([store.read("depth", v) for v in views]))
    assert store.read_views("depth", []).shape == (0, H, W)


def test_read_views_names_the_missing_or_damaged_view(tmp_path):
    store = _filled(tmp_path)
    store._chunk_path("prob", 5).unlink()
    with pytest.raises(CorruptChunkError) as info:
        store.read_views("prob", range(V))
    assert (info.value.view, info.value.reason) == (5, "missing")
    _flip_a_byte(store._chunk_path("depth", 2))
    with pytest.raises(CorruptChunkError) as info:
        store.read_views("depth", range(V))
    assert (info.value.view, info.value.reason) == (2, "corrupt")


def test_batched_verify_drops_exactly_the_damaged_views(tmp_path):
    store = _filled(tmp_path)
    _flip_a_byte(store._chunk_path("depth", 2))
    store._chunk_path("prob", 6).unlink()
    ctx = RunContext(out=str(tmp_path / "out"), scene_path="", work_dir="", scene_fingerprint="",
                     checkpoint_fingerprint="", ground_frame={}, product_frame={}, config=None,
                     registry=REGISTRY)
    report = verify_task(ctx, "infer", tuple(range(V)))
    assert report.failed == (2, 6)
    assert report.computed == (0, 1, 3, 4, 5, 7)
    assert store.done_keys("infer") == [0, 1, 3, 4, 5, 7]
    again = verify_task(ctx, "infer", (0, 1, 3, 4, 5, 7))    # the intact views stay done
    assert again.failed == () and store.done_keys("infer") == [0, 1, 3, 4, 5, 7]


def test_verify_tasks_hold_a_bounded_number_of_bytes():
    assert views_per_task(24, 32) == 256
    assert views_per_task(576, 768) == 37          # 64 MiB of float32 (H, W) views
    assert views_per_task(8000, 8000) == 1
