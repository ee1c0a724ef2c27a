"""``d2hc run SCENE s3://BUCKET/PREFIX`` against a real S3 server (moto's, on a free local port):
the same bytes as a local run, a resume after a stop mid-infer, ``d2hc status`` on the URL, and
one-line errors for URLs that cannot be used."""

from __future__ import annotations

import json
import logging
import os
import socket
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("s3fs")
pytest.importorskip("moto.server")

from pipeline import run_location as run_location_module   # noqa: E402
from pipeline.cli import main                               # noqa: E402
from pipeline.runner import run_pipeline                     # noqa: E402
from pipeline.store import CorruptChunkError, RunStore       # noqa: E402
from pipeline.stages.registry import REGISTRY                # noqa: E402
from run_helpers import run_args, run_config, store_arrays   # noqa: E402
from test_bad_inputs import one_error_line                   # noqa: E402

SYNC = "cluster.scheduler_address=synchronous"
# the files whose bytes hold times, process ids or the folder's path, the local report, and
# the resolved config (the reference ran on a LocalCluster, the S3 run in this process)
VARYING = ("run.json", "tasks.jsonl", "report.html", "report_files/", "done/", "failures/",
           "work/", "config.yaml", "store.zarr/zarr.json")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _fresh_clients() -> None:
    """Forget the file system clients made so far (they hold the credentials they found)."""
    import s3fs

    run_location_module._cached.cache_clear()
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def s3():
    """An S3 file system on a moto server of this module, with the environment that reaches it
    (worker processes inherit it) and the bucket ``runs``."""
    import s3fs
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    _fresh_clients()
    fs = s3fs.S3FileSystem(use_listings_cache=False)
    fs.mkdir("runs")
    yield fs
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    _fresh_clients()
    server.stop()


@pytest.fixture(scope="module")
def local_run(reference_run):
    """The local reference run folder of ``run_scene`` (2 worker processes)."""
    return reference_run[0]


def _local_files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*")
            if p.is_file() and not p.relative_to(out).as_posix().startswith(VARYING)}


def _remote_files(fs, prefix: str) -> dict[str, bytes]:
    return {key[len(prefix) + 1:]: fs.cat_file(key) for key in fs.find(prefix)
            if not key[len(prefix) + 1:].startswith(VARYING)}


def _assert_same_files(fs, prefix: str, local: Path) -> None:
    expected, got = _local_files(local), _remote_files(fs, prefix)
    assert sorted(got) == sorted(expected)
    differ = [name for name in expected if got[name] != expected[name]]
    assert not differ, differ


def test_a_run_on_s3_stopped_mid_infer_resumes_to_the_bytes_of_a_local_run(s3, run_scene,
                                                                          local_run, monkeypatch,
                                                                          capsys):
    """One S3 run (each costs ~950 requests): stopped after 3 views, resumed, and then every
    product, tile, raster block and zarr chunk equals the local run's, byte for byte."""
    url, written = "s3://runs/resumed", []
    write_view = RunStore.write_view

    def stop_at_the_fourth_view(self, stage, view, info=None, **arrays):
        if stage == "infer" and len(written) == 3:
            raise KeyboardInterrupt   # as Ctrl-C would, between two views
        write_view(self, stage, view, info, **arrays)
        written.append(view)

    monkeypatch.setattr(RunStore, "write_view", stop_at_the_fourth_view)
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(run_scene[0], url, run_config(SYNC))
    monkeypatch.undo()
    done = sorted(k[:-5] for k in (p.rsplit("/", 1)[-1] for p in
                                   s3.find("runs/resumed/done/infer")))
    assert done == [f"{v:06d}" for v in written] and len(done) == 3
    before = {v: s3.cat_file(f"runs/resumed/done/infer/{v}.json") for v in done}
    assert json.loads(s3.cat_file("runs/resumed/run.json"))["state"] == "stopped"
    capsys.readouterr()
    assert main(["status", url]) == 3
    assert "3/8" in capsys.readouterr().out

    summary = run_pipeline(run_scene[0], url, run_config(SYNC))
    assert summary.complete and summary.out == url
    assert {"s3://runs/resumed/merged.ply", "s3://runs/resumed/dsm.tif"} <= set(summary.products)
    redone = sorted(v for r in summary.reports if r.stage == "infer" for v in r.computed)
    assert redone == sorted(set(range(8)) - set(written))
    for v, marker in before.items():   # the views done before the stop were kept
        assert s3.cat_file(f"runs/resumed/done/infer/{v}.json") == marker
    _assert_same_files(s3, "runs/resumed", local_run)
    assert "store.zarr/depth/c/7/0/0" in _remote_files(s3, "runs/resumed")
    expected, got = store_arrays(local_run), store_arrays(url)
    for name in expected:
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
    assert json.loads(s3.cat_file("runs/resumed/run.json"))["state"] == "complete"
    assert s3.cat_file("runs/resumed/tasks.jsonl").count(b"\n") >= len(summary.reports)
    assert not s3.exists("runs/resumed/report.html")   # the report reads local folders only
    capsys.readouterr()
    assert main(["status", url]) == 0
    printed = capsys.readouterr().out
    assert f"run {url}: complete" in printed and "8/8" in printed, printed


def _run_error(url, capsys) -> str:
    """The error line of ``d2hc run`` into ``url`` (refused before the scene is read)."""
    capsys.readouterr()
    assert main(["run", "no-scene", url, "--no-progress", *run_args(SYNC)]) == 2
    return one_error_line(capsys)


@pytest.mark.parametrize("url, expected", [
    ("s3://", "expected s3://BUCKET/PREFIX"),
    ("s3:///prefix", "expected s3://BUCKET/PREFIX"),
    ("ftp://host/run", "expected a local folder or an object store URL"),
    ("file:///tmp/run", "give the path itself (/tmp/run)"),
    ("s3://no-such-bucket/run", "no bucket 'no-such-bucket' at that endpoint"),
])
def test_an_unusable_url_is_one_line_naming_it(s3, url, expected, tmp_path, monkeypatch,
                                               capsys):
    monkeypatch.chdir(tmp_path)
    line = _run_error(url, capsys)
    assert url in line and expected in line, line
    assert list(tmp_path.iterdir()) == []                  # no ./s3:/... folder


def test_no_credentials_is_one_line_naming_the_url(s3, tmp_path, monkeypatch, capsys):
    for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_PROFILE"):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))
    _fresh_clients()
    try:
        line = _run_error("s3://runs/nocreds", capsys)
    finally:
        monkeypatch.undo()
        _fresh_clients()
    assert "s3://runs/nocreds" in line and "NoCredentialsError" in line, line
    assert "expected credentials (AWS_ACCESS_KEY_ID" in line, line
    assert not s3.exists("runs/nocreds")


def test_eval_reads_products_from_s3(s3, run_scene, local_run, capsys):
    """``d2hc eval --dsm s3://.../dsm.tif GT.ply`` gives the figures of the local DSM."""
    gt = str(run_scene[0] / "gt_points.ply")
    s3.put_file(str(local_run / "dsm.tif"), "runs/eval/dsm.tif")
    results = []
    for dsm in (str(local_run / "dsm.tif"), "s3://runs/eval/dsm.tif"):
        capsys.readouterr()
        assert main(["eval", "--dsm", dsm, gt]) == 0
        results.append(json.loads(capsys.readouterr().out)["dsm"])
    assert results[1].pop("dsm") == "s3://runs/eval/dsm.tif"
    results[0].pop("dsm")
    assert results[1] == results[0]


def test_an_upload_happens_only_once_the_file_is_whole(s3):
    location = run_location_module.run_location("s3://runs/uploads")
    with pytest.raises(RuntimeError), location.writing("dsm.tif") as path:
        path.write_bytes(b"half")
        raise RuntimeError("the encoder failed")
    assert not location.exists("dsm.tif")
    with location.writing("dsm.tif") as path:
        path.write_bytes(b"whole")
        assert not location.exists("dsm.tif")   # not before the block ends
    assert location.read_bytes("dsm.tif") == b"whole"
    assert not path.exists()                    # the local copy is gone


def test_a_store_whose_creation_was_cut_short_is_created_again(s3, monkeypatch):
    url = "s3://runs/halfmade"
    prints = {n: "x" for n in REGISTRY.fingerprint_names}

    def cut(self, group, *shape):
        group.create_array("depth", shape=(2, 4, 4), dtype="f4")
        raise KeyboardInterrupt

    monkeypatch.setattr(RunStore, "_create_arrays", cut)
    with pytest.raises(KeyboardInterrupt):
        RunStore.create_or_open(url, REGISTRY, 2, 4, 4, prints, {})
    monkeypatch.undo()
    with pytest.raises(ValueError, match="is not a d2hc run store"):
        RunStore.open(url, REGISTRY)         # a worker never trusts it
    store = RunStore.create_or_open(url, REGISTRY, 2, 4, 4, prints, {})
    assert store.shape == (2, 4, 4)
    store.write_view("infer", 1, depth=np.ones((4, 4)), prob=np.zeros((4, 4)))
    assert RunStore.open(url, REGISTRY).read("depth", 1).sum() == 16
    with pytest.raises(CorruptChunkError, match="no chunk at s3://runs/halfmade/store.zarr/"):
        store.read("depth", 0)


def test_report_and_status_on_a_url_answer_in_one_line(s3, capsys):
    capsys.readouterr()
    assert main(["report", "s3://runs/resumed"]) == 2
    line = one_error_line(capsys)
    assert "s3://runs/resumed is a URL" in line and "d2hc report DIR" in line, line
    assert main(["status", "s3://runs/nothing-here"]) == 2
    line = one_error_line(capsys)
    assert "no run store at s3://runs/nothing-here/store.zarr" in line, line
