"""Run store on real zarr 3 folders: round trips, checksums, concurrent writers, fingerprints."""

import multiprocessing
import pickle

import numpy as np
import pytest

from pipeline.store import CorruptChunkError, IncompatibleStoreError, RunStore
from pipeline.stages.registry import REGISTRY

V, H, W = 6, 5, 7
FPS = {name: f"fp-{name}" for name in REGISTRY.fingerprint_names}
CONFIG = {"infer": {"num_depths": 256}, "filter": {"prob_min": 0.4}}


def _infer_arrays(view):
    rng = np.random.default_rng(view)
    return {"depth": rng.uniform(1, 5, (H, W)).astype(np.float32),
            "prob": rng.uniform(0, 1, (H, W)).astype(np.float32)}


def _filter_arrays(view):
    rng = np.random.default_rng(100 + view)
    mask = rng.uniform(size=(H, W)) > 0.5
    return {"filtered_depth": np.where(mask, 3.0, 0.0).astype(np.float32), "mask": mask,
            "c_geo": rng.uniform(0, 9, (H, W)).astype(np.float32),
            "num_consistent": rng.integers(0, 8, (H, W)).astype(np.uint8),
            "ground_bounds": np.array([-1.5, 2.0, 3.25, 4.0]), "num_points": np.int64(mask.sum())}


def _store(tmp_path, **kw):
    return RunStore.create_or_open(tmp_path / "out", REGISTRY, V, H, W, kw.pop("fps", FPS),
                                   CONFIG, **kw)


def _chunk_file(store, name, view):
    return store._chunk_path(name, view)


def test_round_trip(tmp_path):
    store = _store(tmp_path)
    store.write_view("infer", 0, **_infer_arrays(0))
    store.write_view("infer", 4, **_infer_arrays(4))
    store.write_view("filter", 0, **_filter_arrays(0))
    again = pickle.loads(pickle.dumps(RunStore.open(tmp_path / "out", REGISTRY)))
    for view in (0, 4):
        for name, expected in _infer_arrays(view).items():
            np.testing.assert_array_equal(again.read(name, view), expected)
    got = again.read_view("filter", 0)
    for name, expected in _filter_arrays(0).items():
        np.testing.assert_array_equal(got[name], expected)
    assert got["mask"].dtype == bool and got["num_consistent"].dtype == np.uint8
    assert again.done_keys("infer") == [0, 4]
    np.testing.assert_array_equal(again.done_mask("infer"), [1, 0, 0, 0, 1, 0])
    assert again.is_done("filter", 0) and not again.is_done("filter", 4)
    assert again.shape == (V, H, W) and again.config == CONFIG
    with pytest.raises(CorruptChunkError, match="not written yet"):
        again.read("depth", 1)
    # a view whose data equals the fill value still has its chunks
    zeros = {"depth": np.zeros((H, W), np.float32), "prob": np.zeros((H, W), np.float32)}
    store.write_view("infer", 2, **zeros)
    assert store.is_done("infer", 2, verify=True)


def test_write_view_checks_names_shapes_and_kinds(tmp_path):
    store = _store(tmp_path)
    with pytest.raises(ValueError, match="expected arrays"):
        store.write_view("infer", 0, depth=np.zeros((H, W), np.float32))
    with pytest.raises(ValueError, match="shape"):
        store.write_view("infer", 0, depth=np.zeros((W, H)), prob=np.zeros((H, W)))
    bad = _filter_arrays(0) | {"mask": np.zeros((H, W), np.float32)}
    with pytest.raises(ValueError, match="mask must be bool"):
        store.write_view("filter", 0, **bad)
    with pytest.raises(IndexError):
        store.write_view("infer", V, **_infer_arrays(0))
    assert store.done_keys("infer") == [] and store.done_keys("filter") == []


def test_corrupt_or_lost_chunks_are_detected_and_redone(tmp_path):
    store = _store(tmp_path)
    for view in range(3):
        store.write_view("infer", view, **_infer_arrays(view))
    path = _chunk_file(store, "depth", 1)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptChunkError, match="corrupt") as info:
        store.read("depth", 1)
    assert (info.value.array, info.value.view, info.value.reason) == ("depth", 1, "corrupt")
    _chunk_file(store, "prob", 2).unlink()  # a chunk lost after its marker was written
    assert store.is_done("infer", 1) and store.is_done("infer", 2)  # markers alone say done
    assert store.damaged_arrays("infer", 1) == ["depth"]
    assert not store.is_done("infer", 1, verify=True)
    assert not store.is_done("infer", 2, verify=True)
    assert store.done_keys("infer") == [0]  # the markers are gone: both views will be redone
    np.testing.assert_array_equal(store.read("prob", 1), _infer_arrays(1)["prob"])
    store.write_view("infer", 1, **_infer_arrays(1))
    assert store.is_done("infer", 1, verify=True)
    np.testing.assert_array_equal(store.read("depth", 1), _infer_arrays(1)["depth"])


def test_interrupted_rewrite_leaves_the_view_not_done(tmp_path, monkeypatch):
    store = _store(tmp_path)
    store.write_view("infer", 3, **_infer_arrays(3))
    real = store._array

    def crash_on_prob(name):
        if name == "prob":
            raise KeyboardInterrupt  # the worker dies after writing depth
        return real(name)

    monkeypatch.setattr(store, "_array", crash_on_prob)
    with pytest.raises(KeyboardInterrupt):
        store.write_view("infer", 3, **_infer_arrays(4))
    assert not store.is_done("infer", 3)


def _worker(store, views):
    for view in views:
        store.write_view("infer", view, **_infer_arrays(view))
        store.mark_done("fuse", f"t_000_{view:03d}")
        if view % 5 == 0:
            store.mark_failed("filter", view, ValueError(f"no points in view {view}"), label=f"v{view}")


def test_two_processes_writing_distinct_views_lose_nothing(tmp_path):
    store = RunStore.create_or_open(tmp_path / "out", REGISTRY, 24, H, W, FPS, CONFIG)
    ctx = multiprocessing.get_context("spawn")
    jobs = [ctx.Process(target=_worker, args=(store, range(i, 24, 2))) for i in (0, 1)]
    for job in jobs:
        job.start()
    for job in jobs:
        job.join(timeout=120)
        assert job.exitcode == 0
    assert store.done_keys("infer") == list(range(24))
    assert store.done_keys("fuse") == [f"t_000_{v:03d}" for v in range(24)]
    for view in range(24):
        np.testing.assert_array_equal(store.read("depth", view), _infer_arrays(view)["depth"])
    failed = store.failures("filter")
    assert [f.key for f in failed] == [0, 5, 10, 15, 20]
    assert failed[1].error == "ValueError: no points in view 5" and failed[1].label == "v5"
    assert "Traceback" not in failed[1].error and "ValueError" in failed[1].traceback


def test_failure_then_success_clears_the_record(tmp_path):
    store = _store(tmp_path)
    store.mark_failed("infer", 2, "CUDA out of memory", label="00000002")
    assert not store.is_done("infer", 2)
    assert [(f.key, f.error) for f in store.failures()] == [(2, "CUDA out of memory")]
    store.write_view("infer", 2, **_infer_arrays(2))
    assert store.failures() == [] and store.is_done("infer", 2)


PRODUCTS = ["dsm", "ortho", "report"]


@pytest.mark.parametrize("changed, invalid", [
    ({}, []),
    ({"scene": "other"}, ["infer", "filter", "tile", "fuse", "merge", *PRODUCTS]),
    ({"checkpoint": "other"}, ["infer", "filter", "tile", "fuse", "merge", *PRODUCTS]),
    ({"config/filter": "other"}, ["filter", "tile", "fuse", "merge", *PRODUCTS]),
    ({"config/fuse": "x", "config/merge": "y"}, ["fuse", "merge", *PRODUCTS]),
    ({"config/merge": "other"}, ["merge", *PRODUCTS]),
    ({"config/dsm": "other"}, PRODUCTS),
    ({"config/ortho": "other"}, ["ortho", "report"]),
])
def test_fingerprint_changes_invalidate_exactly_the_later_stages(tmp_path, changed, invalid):
    store = _store(tmp_path)
    assert store.check_compatible(FPS | changed) == invalid


def _mark_everything(store):
    for view in range(V):
        store.write_view("infer", view, **_infer_arrays(view))
        store.write_view("filter", view, **_filter_arrays(view))
    store.mark_done("tile", "grid")
    store.mark_done("fuse", "t_000_000")
    store.mark_failed("fuse", "t_000_001", "boom")
    store.mark_done("merge", "ply")


def test_changed_inputs_refuse_unless_restarted_from_the_right_stage(tmp_path):
    store = _store(tmp_path)
    _mark_everything(store)
    assert store.summary()[3] == ("fuse", 1, 1, None)
    new = FPS | {"config/filter": "stricter"}
    with pytest.raises(IncompatibleStoreError, match="config/filter changed.*--restart-from filter"):
        _store(tmp_path, fps=new)
    with pytest.raises(IncompatibleStoreError, match="keep stale filter"):
        _store(tmp_path, fps=new, restart_from="fuse")
    assert store.done_keys("fuse") == ["t_000_000"]  # a refused restart clears nothing
    store = _store(tmp_path, fps=new, restart_from="filter")
    assert store.done_keys("infer") == list(range(V))
    assert [store.done_keys(s) for s in ("filter", "tile", "fuse", "merge")] == [[]] * 4
    assert store.failures() == []
    assert store.summary() == [("infer", V, 0, V), ("filter", 0, 0, V), ("tile", 0, 0, 1),
                               ("fuse", 0, 0, None), ("merge", 0, 0, 1), ("dsm", 0, 0, None),
                               ("ortho", 0, 0, None), ("report", 0, 0, 1)]
    # the new fingerprints are recorded: the same inputs now open, the old ones are refused
    assert _store(tmp_path, fps=new).check_compatible(new) == []
    with pytest.raises(IncompatibleStoreError):
        _store(tmp_path, fps=FPS)


def test_restart_from_a_stage_clears_only_it_and_later_ones(tmp_path):
    store = _store(tmp_path)
    _mark_everything(store)
    store.restart_from("fuse")
    assert store.done_keys("infer") == list(range(V)) and store.done_keys("filter") == list(range(V))
    assert store.done_keys("tile") == ["grid"]
    assert store.done_keys("fuse") == [] and store.done_keys("merge") == []
    assert store.failures("fuse") == []
    store.restart_from("infer")
    assert all(store.done_keys(s) == [] for s in ("infer", "filter", "tile"))
    with pytest.raises(ValueError, match="unknown stage 'fusion'"):
        store.restart_from("fusion")


def test_a_store_of_an_older_d2hc_adopts_the_new_stages(tmp_path):
    store = _store(tmp_path)
    _mark_everything(store)
    group = store._open_group()
    stages = store.recorded_fingerprints()
    for name in PRODUCTS:            # as a store written before the raster stages existed
        del stages[name]
    group.attrs.update({"stages": stages})
    reopened = _store(tmp_path)      # no IncompatibleStoreError, nothing cleared
    assert reopened.check_compatible(FPS) == []
    assert reopened.done_keys("merge") == ["ply"] and reopened.done_keys("fuse") == ["t_000_000"]
    assert set(PRODUCTS) <= set(reopened.recorded_fingerprints())


def test_reopening_with_another_shape_is_a_clear_error(tmp_path):
    _store(tmp_path)
    with pytest.raises(IncompatibleStoreError, match=r"holds 6 views of 5x7.*this run has 6 views of 5x8"):
        RunStore.create_or_open(tmp_path / "out", REGISTRY, V, H, W + 1, FPS, CONFIG)
    with pytest.raises(IncompatibleStoreError, match="holds 6 views"):
        RunStore.create_or_open(tmp_path / "out", REGISTRY, V + 1, H, W, FPS, CONFIG)
    with pytest.raises(FileNotFoundError, match="no run store"):
        RunStore.open(tmp_path / "elsewhere", REGISTRY)
    with pytest.raises(ValueError, match="missing"):
        RunStore.create_or_open(tmp_path / "new", REGISTRY, V, H, W, {"scene": "x"},
                                CONFIG)


def test_report_reads_kept_shares_in_blocks_and_names_a_damaged_mask(tmp_path):
    """The report's kept-pixel shares read the masks a block at a time; a damaged mask costs
    only its own view (named in the error), whichever block it falls in."""
    from pipeline.report.inputs import filter_kept_shares

    store = _store(tmp_path)
    for view in range(V):
        store.write_view("filter", view, **_filter_arrays(view))
    expected = [_filter_arrays(v)["mask"].mean() for v in range(V)]
    for block_bytes in (1, 2 * H * W, 1 << 20):       # a view, two views, all at once
        views, shares, errors = filter_kept_shares(store, list(range(V)), block_bytes)
        assert views == list(range(V)) and not errors
        np.testing.assert_allclose(shares, expected, rtol=1e-12)
    path = _chunk_file(store, "mask", 3)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    for block_bytes in (1, 2 * H * W, 1 << 20):
        views, shares, errors = filter_kept_shares(store, list(range(V)), block_bytes)
        assert views == [0, 1, 2, 4, 5]
        np.testing.assert_allclose(shares, [expected[v] for v in views], rtol=1e-12)
        assert len(errors) == 1 and "mask" in errors[0] and "3" in errors[0]


def test_chunks_the_store_writes_are_the_bytes_zarr_writes(tmp_path):
    """Per-view chunks are written straight to their files (not through zarr's chunk
    pipeline): each must be the very bytes zarr writes for the same values, read back by
    zarr itself, and a rewrite must replace the old chunk whole."""
    import zarr

    store = _store(tmp_path)
    arrays = {**_infer_arrays(0), **_filter_arrays(0)}
    store.write_view("infer", 0, **_infer_arrays(0))
    store.write_view("filter", 0, **_filter_arrays(0))
    group = zarr.open_group(tmp_path / "out" / "store.zarr", mode="r+")
    for name, value in arrays.items():
        array = group[name].with_config({"write_empty_chunks": True})
        array[5] = np.asarray(value).astype(array.dtype)          # zarr's own write
        assert _chunk_file(store, name, 0).read_bytes() == _chunk_file(store, name, 5).read_bytes()
        np.testing.assert_array_equal(array[0], value)
    store.write_view("infer", 0, **_infer_arrays(3))              # rewritten whole
    np.testing.assert_array_equal(group["depth"][0], _infer_arrays(3)["depth"])
    np.testing.assert_array_equal(store.read("prob", 0), _infer_arrays(3)["prob"])
    leftovers = [p for p in (tmp_path / "out" / "store.zarr").rglob("*") if ".tmp-" in p.name]
    assert leftovers == []
