"""The cluster connection: a LocalCluster listens on loopback only; a ``tls://`` scheduler works
with certificates from the config and fails clearly without them; a scheduler that dies mid-run
stops the run with exit 1 and a message, and the run resumes."""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from pipeline.cli import main
from pipeline.config import ClusterSection
from pipeline.runner.cluster import open_client
from run_helpers import run_args

SCHEDULER = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
WORKER = [sys.executable, "-m", "distributed.cli.dask_worker"]


def listening_addresses(pids: set[int]) -> set[str]:
    """IP addresses that TCP sockets of the processes ``pids`` listen on."""
    return {c.laddr.ip for c in psutil.net_connections("tcp")
            if c.status == psutil.CONN_LISTEN and c.pid in pids}


def test_a_local_cluster_and_its_dashboard_listen_on_loopback_only():
    cluster = ClusterSection(n_workers=1, dashboard_address=":0")
    with open_client(cluster, torch_threads=1) as client:
        info = client.scheduler_info()
        pids = {os.getpid()} | {p.pid for p in psutil.Process().children(recursive=True)}
        addresses = listening_addresses(pids)
        dashboard = info["services"]["dashboard"]
        address = client.scheduler.address
    assert address.startswith("tcp://127.0.0.1:")
    assert dashboard > 0 and addresses == {"127.0.0.1"}, addresses


# --- TLS ------------------------------------------------------------------------------------
def _certificates(folder: Path) -> dict[str, Path]:
    """A self-signed CA and, signed by it, a certificate + key for 127.0.0.1 (used by the
    scheduler, the worker and the client alike); and a second, unrelated CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def name(text):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, text)])

    def build(subject, issuer, key, signer, ca: bool):
        builder = (x509.CertificateBuilder().subject_name(name(subject)).issuer_name(name(issuer))
                   .public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5))
                   .not_valid_after(now + datetime.timedelta(days=1))
                   .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if not ca:
            builder = builder.add_extension(x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
        return builder.sign(signer, hashes.SHA256())

    def write(path, cert=None, key=None):
        if cert is not None:
            path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        else:
            path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                               serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
        return path

    ca_key, other_key, key = (ec.generate_private_key(ec.SECP256R1()) for _ in range(3))
    ca = build("d2hc test CA", "d2hc test CA", ca_key, ca_key, ca=True)
    other = build("another CA", "another CA", other_key, other_key, ca=True)
    cert = build("127.0.0.1", "d2hc test CA", key, ca_key, ca=False)
    return {"ca": write(folder / "ca.pem", cert=ca), "other_ca": write(folder / "other.pem", other),
            "cert": write(folder / "cert.pem", cert=cert), "key": write(folder / "key.pem", key=key)}


@contextlib.contextmanager
def dask_cluster(folder: Path, *options: str, worker_options: tuple[str, ...] = ()):
    """(address, scheduler process) of a ``dask scheduler`` and one ``dask worker`` on loopback,
    both started with ``options`` (e.g. TLS files), the worker also with ``worker_options``;
    stopped on exit."""
    scheduler_file = folder / "scheduler.json"
    procs = [subprocess.Popen([*SCHEDULER, "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(scheduler_file),
                               *options], stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        procs.append(subprocess.Popen([*WORKER, address, "--nthreads", "1", "--host",
                                       "127.0.0.1", "--no-dashboard", *options,
                                       *worker_options],
                                      stderr=subprocess.DEVNULL))
        yield address, procs[0]
    finally:
        for proc in reversed(procs):
            proc.kill()
            proc.wait(30)


@pytest.fixture(scope="module")
def tls_cluster(tmp_path_factory):
    """(address, certificate files) of a cluster on loopback speaking TLS only."""
    folder = tmp_path_factory.mktemp("tls")
    files = _certificates(folder)
    tls = ["--tls-ca-file", str(files["ca"]), "--tls-cert", str(files["cert"]),
           "--tls-key", str(files["key"])]
    with dask_cluster(folder, "--protocol", "tls", *tls) as (address, _):
        yield address, files


def _tls_settings(files, ca="ca") -> list[str]:
    return ["--set", f"cluster.tls_ca_file={files[ca]}", "--set",
            f"cluster.tls_cert_file={files['cert']}", "--set", f"cluster.tls_key_file={files['key']}"]


def test_a_run_on_a_tls_scheduler_matches_the_local_run(tls_cluster, run_scene, reference_run,
                                                       tmp_path):
    address, files = tls_cluster
    assert address.startswith("tls://127.0.0.1:")
    out = tmp_path / "out"
    assert main(["run", str(run_scene[0]), str(out), "--scheduler", address, "--no-progress",
                 *run_args(), *_tls_settings(files)]) == 0
    assert (out / "merged.ply").read_bytes() == (reference_run[0] / "merged.ply").read_bytes()


def test_tls_without_certificates_or_with_the_wrong_ca_is_refused(tls_cluster, run_scene,
                                                                 tmp_path, capsys):
    address, files = tls_cluster
    out = tmp_path / "out"
    base = ["run", str(run_scene[0]), str(out), "--scheduler", address, "--no-progress",
            *run_args("cluster.connect_timeout_s=3")]
    assert main(base) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "cluster.tls_ca_file, cluster.tls_cert_file, cluster.tls_key_file" in line, line

    assert main([*base, *_tls_settings(files, ca="other_ca")]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert address in line and "no Dask scheduler answered within 3 s" in line, line
    assert "tls_ca_file signed" in line

    assert main([*base, *_tls_settings({**files, "key": tmp_path / "nope.pem"})]) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "cluster.tls_key_file" in line and "nope.pem" in line and "PEM" in line, line


# --- a scheduler that dies mid-run ----------------------------------------------------------
def test_a_scheduler_that_dies_mid_run_stops_it_resumably(run_scene, tmp_path, capsys):
    out = tmp_path / "out"
    slow = ["model.depth.num_depths=192", "cluster.infer_views_per_task=1"]
    with dask_cluster(tmp_path) as (address, scheduler):
        run = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", str(run_scene[0]),
                                str(out), "--scheduler", address, "--no-progress",
                                *run_args(*slow)], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
        done = out / "done" / "infer"
        while run.poll() is None and len(list(done.glob("*.json"))) < 2:
            time.sleep(0.05)
        scheduler.kill()
        err = run.communicate(timeout=120)[1]
    assert run.returncode == 1, err
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("d2hc run: stopped: lost the Dask scheduler " + address), last
    assert "run the same command again" in last
    assert not (out / "failures" / "infer").exists() or not any((out / "failures").rglob("*.json"))
    state = json.loads((out / "run.json").read_text())
    assert state["state"] == "stopped" and "SchedulerLost" in state["error"]

    kept = {p.name: p.read_bytes() for p in done.glob("*.json")}
    assert 2 <= len(kept) < 8
    # resumable: d2hc status reports it stopped with its views kept (resuming a stopped run
    # redoes only what is missing: test_run_stop.py, test_run_resume.py)
    assert main(["status", str(out)]) == 3
    status = capsys.readouterr().out
    assert "stopped" in status and f"{len(kept)}/8" in status, status


def test_a_preloaded_worker_has_torch_and_the_stages_before_any_run(tmp_path):
    """The README's recipes start workers with ``--preload pipeline.worker_preload``: they
    import torch and the stages when they start, not in the first seconds of a run."""
    from distributed import Client

    modules = ("torch", "pipeline.stages.registry", "pipeline.stages.infer", "pipeline.report",
               "pipeline.scene.readers", "pipeline.io.las")
    for preload in ((), ("--preload", "pipeline.worker_preload")):
        folder = tmp_path / ("preloaded" if preload else "plain")
        folder.mkdir()
        with dask_cluster(folder, worker_options=preload) as (address, _), \
                Client(address, timeout=60) as client:
            client.wait_for_workers(1, timeout=120)
            imported = client.run(lambda: [m in sys.modules for m in modules])
            assert list(imported.values()) == [[bool(preload)] * len(modules)], imported


# --- connecting while the run is prepared ----------------------------------------------------
def test_a_refused_scene_on_an_external_scheduler_is_told_and_leaves_no_client(tmp_path, capsys):
    """With ``--scheduler`` the driver connects while it reads the scene. A scene it refuses is
    still the error the user sees (exit 2, naming the scene), and the connection made
    meanwhile is closed: the scheduler has no client of the run left."""
    from distributed import LocalCluster

    scene = tmp_path / "scene"
    (scene / "cams").mkdir(parents=True)        # a scene folder with no views
    (scene / "pair.txt").write_text("0\n")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=":0") as cluster:
        before = set(cluster.scheduler.clients)
        code = main(["run", str(scene), str(tmp_path / "out"), "--scheduler",
                     cluster.scheduler_address, "--no-progress"])
        assert code == 2
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert str(scene) in line, line
        deadline = time.monotonic() + 10
        while set(cluster.scheduler.clients) - before and time.monotonic() < deadline:
            time.sleep(0.05)
        assert set(cluster.scheduler.clients) - before == set()
    assert not (tmp_path / "out").exists()
