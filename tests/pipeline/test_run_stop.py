"""Stopping ``d2hc run`` from outside: SIGTERM (what a batch scheduler or ``kill`` sends) stops
the driver as a lost scheduler does: one line, exit 143, its LocalCluster closed without
stragglers or leaked semaphores, ``OUT/run.json`` stopped, and the same command continues."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from pipeline.cli import main
from pipeline.run_status import run_status
from pipeline.stages.registry import REGISTRY
from run_helpers import run_args


def _infer_markers(out) -> list:
    folder = out / "done" / "infer"
    return list(folder.glob("*.json")) if folder.is_dir() else []


def _wait_for_marker(out, proc, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not _infer_markers(out):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, f"no view was inferred in {timeout_s:.0f} s"
        time.sleep(0.01)


def _group_gone(pgid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_sigterm_stops_the_run_resumably(run_scene, reference_run, tmp_path, capsys):
    out = tmp_path / "out"
    command = [sys.executable, "-m", "pipeline.cli", "run", str(run_scene[0]), str(out),
               "--no-progress", *run_args()]
    proc = subprocess.Popen(command, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_marker(out, proc)
        os.kill(proc.pid, signal.SIGTERM)            # the driver only, as `kill PID` does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert _group_gone(proc.pid, 10), "worker processes outlived the driver"
    lines = [line for line in err.splitlines() if "d2hc run:" in line]
    assert lines == ["d2hc run: stopped: terminated by SIGTERM; run the same command again to "
                     "continue"], err
    for noise in ("Traceback", "leaked semaphore", "still alive after", "Terminated\n"):
        assert noise not in err, err
    state = json.loads((out / "run.json").read_text())
    assert state["state"] == "stopped" and "SIGTERM" in state["error"]
    assert run_status(out, REGISTRY).state == "stopped"

    capsys.readouterr()
    assert main(["run", str(run_scene[0]), str(out), "--no-progress", "--scheduler",
                 "synchronous", *run_args()]) == 0
    assert (out / "merged.ply").read_bytes() == (reference_run[0] / "merged.ply").read_bytes()
    assert json.loads((out / "run.json").read_text())["state"] == "complete"
