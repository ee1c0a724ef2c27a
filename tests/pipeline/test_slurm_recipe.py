"""The README's dask-jobqueue recipe, for real: ``examples/slurm_run.py`` runs a 12-view survey
on a SLURMCluster whose worker jobs ``sbatch`` starts. Slow (a job's start, a worker's
imports) and only where SLURM answers: ``sbatch`` on PATH, ``sinfo`` listing a node, and
dask-jobqueue installed (README, "dask-jobqueue")."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _slurm_answers() -> bool:
    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        return False
    try:
        nodes = subprocess.run(["sinfo", "-h", "-o", "%N"], capture_output=True, text=True,
                               timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return nodes.returncode == 0 and bool(nodes.stdout.strip())


@pytest.mark.slow
@pytest.mark.skipif(not _slurm_answers(), reason="no SLURM here (sbatch / sinfo)")
def test_the_slurm_recipe_runs_a_survey(tmp_path):
    pytest.importorskip("dask_jobqueue")
    sys.path.insert(0, str(ROOT / "bench"))
    from grid_survey import write_grid_survey

    scene = write_grid_survey(tmp_path / "scene", 12, (48, 36))
    out = tmp_path / "out"
    command = [sys.executable, str(ROOT / "examples" / "slurm_run.py"), str(scene), str(out),
               "--cores", "1", "--memory", "2GB", "--max-jobs", "1",
               "--log-directory", str(tmp_path / "logs")]
    for setting in ("model.estimator=planesweep", "model.depth.num_depths=8",
                    "model.torch_threads=1", "dsm.enabled=false", "ortho.enabled=false"):
        command += ["--set", setting]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "12 views" in done.stdout and "complete" in done.stdout
    assert (out / "merged.ply").stat().st_size > 0
    logs = list((tmp_path / "logs").glob("*.err"))     # the worker ran as a SLURM job
    assert logs and any("Start worker" in p.read_text() for p in logs)
