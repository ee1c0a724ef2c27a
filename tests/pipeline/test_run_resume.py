"""Resuming ``d2hc run``: after SIGKILL of the whole run (driver and cluster) mid-infer only
unfinished views are redone; a changed stage config is refused without ``--restart-from``."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.run_status import run_status
from pipeline.runner import run_pipeline
from pipeline.store import IncompatibleStoreError, RunStore
from pipeline.stages.registry import REGISTRY
from run_helpers import run_args, run_config, store_arrays


def _markers(out, stage) -> dict[str, tuple[str, int]]:
    folder = out / "done" / stage
    if not folder.is_dir():
        return {}
    return {p.name: (p.read_text(), p.stat().st_mtime_ns) for p in folder.glob("*.json")}


def _wait_gone(pgid: int, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"processes of group {pgid} still alive after SIGKILL")


def test_rerun_after_sigkill_redoes_only_unfinished_views(run_scene, reference_run, tmp_path):
    out = tmp_path / "out"
    command = [sys.executable, "-m", "pipeline.cli", "run", str(run_scene[0]), str(out),
               "--no-progress", *run_args()]
    proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not _markers(out, "infer"):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, "no view was inferred in 120 s"
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)   # the driver, its scheduler, nannies and workers
    proc.wait()
    _wait_gone(proc.pid)
    before = _markers(out, "infer")
    assert 1 <= len(before) < 8, "the kill came too late to interrupt the infer stage"
    assert not (out / "merged.ply").exists()
    assert json.loads((out / "run.json").read_text())["state"] == "running"
    status = run_status(out, REGISTRY)  # the driver is gone: the run is reported as stopped
    assert status.state == "stopped"
    assert {s.stage: s.done for s in status.stages}["infer"] == len(before)

    summary = run_pipeline(run_scene[0], out, run_config("cluster.scheduler_address=synchronous"))
    assert summary.complete
    after = _markers(out, "infer")
    assert set(after) == {f"{v:06d}.json" for v in range(8)}
    for name, (text, mtime) in before.items():   # views done before the kill were not redone
        assert after[name] == (text, mtime)
    infer = [r for r in summary.reports if r.stage == "infer"]
    redone = sorted(v for r in infer for v in r.computed)
    assert redone == sorted(set(range(8)) - {int(n[:6]) for n in before})
    # a killed process loses nothing it wrote (the host did not restart): only the views of
    # the newest marker were read back
    newest = max(mtime for _, mtime in before.values())
    read_back = {v for r in summary.reports if r.stage == "verify_infer"
                 for v in (*r.computed, *r.failed)}
    assert read_back <= {int(n[:6]) for n, (_, mtime) in before.items() if mtime == newest}
    # and the outputs are those of an undisturbed run
    reference, _ = reference_run
    expected, got = store_arrays(reference), store_arrays(out)
    for name in expected:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
    assert (out / "merged.ply").read_bytes() == (reference / "merged.ply").read_bytes()


@pytest.fixture()
def finished_copy(reference_run, tmp_path):
    """A copy of the reference run folder (runs on it do not disturb other tests)."""
    out = tmp_path / "out"
    shutil.copytree(reference_run[0], out)
    return out


def test_changed_filter_config_is_refused_without_restart_from(run_scene, finished_copy, capsys):
    before = _markers(finished_copy, "filter")
    status = main(["run", str(run_scene[0]), str(finished_copy), *run_args("filter.dynamic_tau=2.5")])
    err = capsys.readouterr().err
    assert status == 2
    assert "filter: config/filter changed" in err and "--restart-from filter" in err
    assert _markers(finished_copy, "filter") == before      # nothing was touched
    with pytest.raises(IncompatibleStoreError, match="--restart-from filter"):
        run_pipeline(run_scene[0], finished_copy, run_config("filter.dynamic_tau=2.5"),
                     restart_from="fuse")   # a later stage does not cover the change


def test_restart_from_filter_redoes_filter_and_later_only(run_scene, finished_copy):
    infer_before = _markers(finished_copy, "infer")
    filter_before = _markers(finished_copy, "filter")
    kept_before = int(store_arrays(finished_copy)["mask"].sum())
    config = run_config("filter.dynamic_tau=2.5", "cluster.scheduler_address=synchronous")
    summary = run_pipeline(run_scene[0], finished_copy, config, restart_from="filter")
    assert summary.complete
    assert _markers(finished_copy, "infer") == infer_before
    computed = {s.stage: s.computed for s in summary.stages}
    assert computed == {"infer": 0, "filter": 8, "tile": 1, "fuse": summary.num_tiles, "merge": 1,
                        "dsm": summary.num_tiles + 1, "ortho": summary.num_tiles + 2,
                        "report": 1}
    assert all(_markers(finished_copy, "filter")[n] != filter_before[n] for n in filter_before)
    # a stricter tau keeps fewer pixels; the merged cloud follows the new filter
    kept = int(store_arrays(finished_copy)["mask"].sum())
    assert 0 < kept < kept_before and kept == summary.num_points
    # running again with the new config resumes without complaint and does nothing
    again = run_pipeline(run_scene[0], finished_copy, config)
    assert again.complete and sum(s.computed for s in again.stages) == 0


def _age(out, seconds: float) -> None:
    """Every file of the run folder made ``seconds`` older (as a run left an hour ago)."""
    for path in out.rglob("*"):
        if path.is_file():
            st = path.stat()
            os.utime(path, (st.st_atime - seconds, st.st_mtime - seconds))


def _flip_a_byte(path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_resume_lists_every_done_view_and_reads_back_only_the_recent_ones(run_scene,
                                                                           reference_run,
                                                                           finished_copy,
                                                                           monkeypatch):
    out = finished_copy
    monkeypatch.setattr("pipeline.writeback.boot_time", lambda *_: time.time())   # a restart
    store = RunStore.open(out, REGISTRY)
    _age(out, 3600)
    # view 7 was the last inferred before a machine crash; views 1 and 3 lost a chunk
    # afterwards (deleted, and emptied as a crash leaves a file it had not written back)
    for path in (out / "done/infer/000007.json", store._chunk_path("depth", 7)):
        os.utime(path)
    _flip_a_byte(store._chunk_path("depth", 7))
    store._chunk_path("depth", 1).unlink()
    store._chunk_path("prob", 3).write_bytes(b"")
    config = run_config("cluster.scheduler_address=synchronous")
    summary = run_pipeline(run_scene[0], out, config)
    assert summary.complete
    verified = [r for r in summary.reports if r.stage == "verify_infer"]
    assert [r.failed for r in verified] == [(7,)] and all(not r.computed for r in verified)
    assert not [r for r in summary.reports if r.stage == "verify_filter"]   # all an hour old
    redone = sorted(v for r in summary.reports if r.stage == "infer" for v in r.computed)
    assert redone == [1, 3, 7]
    assert (out / "merged.ply").read_bytes() == (reference_run[0] / "merged.ply").read_bytes()

    # a chunk damaged in place an hour after it was written (a bad disk) is seen only by
    # reading every view back: verify_read_back all
    _age(out, 3600)
    _flip_a_byte(store._chunk_path("depth", 5))
    again = run_pipeline(run_scene[0], out, config)
    assert again.complete and sum(s.computed for s in again.stages) == 0
    full = run_pipeline(run_scene[0], out, run_config("cluster.scheduler_address=synchronous",
                                                      "cluster.verify_read_back=all"))
    assert full.complete
    assert sorted(v for r in full.reports if r.stage == "verify_infer" for v in r.failed) == [5]
    assert [v for r in full.reports if r.stage == "infer" for v in r.computed] == [5]
    np.testing.assert_array_equal(store.read("depth", 5), store_arrays(reference_run[0])["depth"][5])
